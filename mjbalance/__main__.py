from mjbalance.cli import main

raise SystemExit(main())
