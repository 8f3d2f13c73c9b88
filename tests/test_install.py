"""A non-editable wheel ships the MJCF files (and tasks/): every model loads from outside the source tree."""

import subprocess
import sys
import textwrap
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.install
@pytest.mark.slow
def test_wheel_installs_and_loads_every_model(tmp_path):
    wheel_dir = tmp_path / "wheel"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheel_dir),
         str(ROOT)],
        check=True,
    )  # fmt: skip
    wheel = next(wheel_dir.glob("mjbalance-*.whl"))
    env_dir = tmp_path / "env"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    # the fresh environment gets the wheel itself; its dependencies come from this environment's site-packages
    site = subprocess.run([str(python), "-c", "import site; print(site.getsitepackages()[0])"],
                          check=True, capture_output=True, text=True).stdout.strip()  # fmt: skip
    deps = [p for p in sys.path if p.endswith("site-packages")]
    (Path(site) / "deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", site, str(wheel)],
                   check=True)  # fmt: skip
    script = textwrap.dedent(
        """
        import mjbalance, mjbalance.core.models as m, mjbalance.constants as C
        from pathlib import Path
        assert "site-packages" in mjbalance.__file__ or "/env/" in mjbalance.__file__, mjbalance.__file__
        assert Path(C.MJCF_DIR).is_relative_to(Path(mjbalance.__file__).parent), C.MJCF_DIR
        for name in C.MODEL_NAMES:
            for foot in ("contact", "pinned"):
                m.load_model(name, foot=foot)
        import importlib.util
        assert importlib.util.find_spec("mjbalance.tasks") is not None
        print("ok")
        """
    )
    out = subprocess.run([str(python), "-c", script], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
