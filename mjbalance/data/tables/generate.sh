#!/usr/bin/env bash
# Regenerates the shipped push tables on one core; resumable: rerun it to continue after an interruption.
# Order: pinned head chains (they feed Table 1, 1% frontier, 12 SLSQP iterations), then contact head, then chest
# (pinned, contact) with a 5% frontier and 5 iterations per entry, to fit the whole in about an hour of one core.
set -euo pipefail
cd "$(dirname "$0")/../../.."
MODELS="one_link two_link three_link four_link"
for m in $MODELS; do
  .venv/bin/mjbalance optimize --model "$m" --foot pinned --kind impulse,constant --sites head \
    --directions +1,-1 --resolution 0.01 --maxiter 12 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
done
for m in $MODELS; do
  .venv/bin/mjbalance optimize --model "$m" --foot contact --kind impulse,constant --sites head \
    --directions +1,-1 --resolution 0.05 --maxiter 5 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
done
for foot in pinned contact; do
  for m in $MODELS; do
    .venv/bin/mjbalance optimize --model "$m" --foot "$foot" --kind impulse,constant --sites chest \
      --directions +1,-1 --resolution 0.05 --maxiter 5 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
  done
done
# 4. push the pinned head frontier of three_link and four_link further: explicit sizes above it, each continued from
#    the largest balanced entry below, with 30 iterations and ftol 1e-8 (the capped runs stop on the fall-penalty
#    plateau after one iteration)
.venv/bin/mjbalance optimize --model three_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 13,13.5,14,14.5,15 --maxiter 30 --ftol 1e-8 --workers 1 --no-progress --out mjbalance/data/tables/three_link.json
.venv/bin/mjbalance optimize --model three_link --foot pinned --kind constant --sites head --directions +1 \
  --sizes 38,40,42,44,46 --maxiter 30 --ftol 1e-8 --workers 1 --no-progress --out mjbalance/data/tables/three_link.json
.venv/bin/mjbalance optimize --model four_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 13.6,14.5,15.5,16.5,17.5 --maxiter 30 --ftol 1e-8 --workers 1 --no-progress --out mjbalance/data/tables/four_link.json
.venv/bin/mjbalance optimize --model two_link --foot pinned --kind constant --sites head --directions +1 \
  --sizes 42,44,46 --maxiter 30 --ftol 1e-8 --workers 1 --no-progress --out mjbalance/data/tables/two_link.json
.venv/bin/mjbalance optimize --model four_link --foot pinned --kind constant --sites head --directions +1 \
  --sizes 48,55,62,70,80 --maxiter 30 --ftol 1e-8 --workers 1 --no-progress --out mjbalance/data/tables/four_link.json
# 5. weighted-LQR starts (48 random weight sets + 48 around the best, seed 0) beside LQR and the previous entry, at
#    sizes above the pinned head frontiers of step 4: SLSQP from the paper's LQR stalls where another stabilizing LQR
#    already keeps more cases balanced. Two models at a time on two cores: STEP5_MODELS selects them (default all).
for m in ${STEP5_MODELS:-$MODELS}; do
  case $m in
    one_link) imp=13.3,13.45; con= ;;
    two_link) imp=15.4,16,16.6,17.2; con=48,50,52,55 ;;
    three_link) imp=15.6,16,16.5,17,17.5,18; con=47,49,52,55 ;;
    four_link) imp=16.5,17,17.5,18,18.5,19,19.5,20; con=60,66,72,80,90,100 ;;
  esac
  .venv/bin/mjbalance optimize --model "$m" --foot pinned --kind impulse --sites head --directions +1 \
    --sizes "$imp" --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
  if [ -n "$con" ]; then
    .venv/bin/mjbalance optimize --model "$m" --foot pinned --kind constant --sites head --directions +1 \
      --sizes "$con" --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
  fi
done
# 6. the pinned head frontiers that step 5 left open (its largest size still balanced), continued the same way
.venv/bin/mjbalance optimize --model three_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 16.2,16.4,16.6,16.8,17.1,17.3,17.6,17.9 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/three_link.json
.venv/bin/mjbalance optimize --model two_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 17.6,18.0,18.4,18.8 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/two_link.json
.venv/bin/mjbalance optimize --model three_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 16.45,16.55,16.7,16.9,17.15,17.4 --maxiter 60 --ftol 1e-8 --lqr-starts 96 --start-seed 1 --workers 1 \
  --no-progress --out mjbalance/data/tables/three_link.json
.venv/bin/mjbalance optimize --model two_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 17.4 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress --out mjbalance/data/tables/two_link.json
for m in two_link three_link; do
  .venv/bin/mjbalance optimize --model $m --foot pinned --kind constant --sites head --directions +1 \
    --sizes 58,61,64,68 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
    --out mjbalance/data/tables/$m.json
done
for args in "two_link 59.5" "three_link 56.5" "two_link 60.2" "three_link 57.2"; do
  set -- $args
  .venv/bin/mjbalance optimize --model $1 --foot pinned --kind constant --sites head --directions +1 --sizes $2 \
    --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress --out mjbalance/data/tables/$1.json
done
# 7. four_link from three_link's entries lifted (the shoulder held by four_link's own LQR gains: the body is then
#    three_link's), beside the other starts; run after three_link's steps (it reads three_link.json)
.venv/bin/mjbalance optimize --model four_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 14,15,16,16.3,16.45,16.7,17.2 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --lift-from three_link --workers 1 \
  --no-progress --out mjbalance/data/tables/four_link.json
for sizes in 56.5,58,59 59.5; do
  .venv/bin/mjbalance optimize --model four_link --foot pinned --kind constant --sites head --directions +1 \
    --sizes $sizes --maxiter 30 --ftol 1e-8 --lqr-starts 48 --lift-from three_link --workers 1 --no-progress \
    --out mjbalance/data/tables/four_link.json
done
# 8. two_link's contact head chains, continued the same way (step 2 capped them at 5 iterations)
for args in "impulse -1 13.8,14.2,14.6" "constant +1 41,42.5,44" "constant -1 38,39,40" "impulse -1 14.4" \
            "constant -1 40.6,41.6" "constant +1 45.5,47" "constant +1 48.5,50,52"; do
  set -- $args
  .venv/bin/mjbalance optimize --model two_link --foot contact --kind $1 --sites head --directions $2 --sizes $3 \
    --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress --out mjbalance/data/tables/two_link.json
done
# 9. every entry verified again under the check made after steps 1-8 (its five cases to rest over 6 s, and the
#    closed-loop spectral radius where the gains hold the robot at most 0.999): entries that swing at half the
#    control rate or drift are marked not balanced (their earlier flag is kept as optimized_balanced)
for m in $MODELS; do
  .venv/bin/mjbalance optimize --model "$m" --sites head,chest --recheck --out "mjbalance/data/tables/$m.json"
done
# 10. the chains step 9 emptied or left with holes, re-optimized with the stability term (the default since step 9)
.venv/bin/mjbalance optimize --model three_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 11.35,11.85,12.35,12.85,13.35,13.85,14.35,14.85,15.35,15.85,16.35,16.85,17.35 --maxiter 30 --ftol 1e-8 \
  --lqr-starts 48 --workers 1 --no-progress --out mjbalance/data/tables/three_link.json
.venv/bin/mjbalance optimize --model two_link --foot pinned --kind constant --sites head --directions +1 \
  --sizes 55.5,56,56.5,57,57.5,58.5,59,60 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/two_link.json
.venv/bin/mjbalance optimize --model two_link --foot contact --kind impulse --sites head --directions +1 \
  --sizes 14.2,14.6,15.0,15.4 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/two_link.json
.venv/bin/mjbalance optimize --model three_link --foot pinned --kind impulse --sites head --directions +1 \
  --sizes 16.05,16.25 --maxiter 60 --ftol 1e-8 --lqr-starts 96 --start-seed 1 --workers 1 --no-progress \
  --out mjbalance/data/tables/three_link.json
.venv/bin/mjbalance optimize --model two_link --foot contact --kind impulse --sites head --directions +1 \
  --sizes 15.8,16.2,16.6,17.0 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/two_link.json
# 11. entries between existing ones where the max push's 1% grid found sizes that the entry above loses (a table
#     entry holds its own five cases, not every size below it)
.venv/bin/mjbalance optimize --model two_link --foot contact --kind impulse --sites head --directions +1 \
  --sizes 12.3,12.6,12.9,13.2,13.5,15.2,15.6,16.0 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/two_link.json
.venv/bin/mjbalance optimize --model three_link --foot contact --kind constant --sites head --directions +1 \
  --sizes 36.1,36.4,36.8 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/three_link.json
.venv/bin/mjbalance optimize --model two_link --foot contact --kind impulse --sites head --directions +1 \
  --sizes 13.7,13.9,14.05,15.3 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --workers 1 --no-progress \
  --out mjbalance/data/tables/two_link.json
# one_link's pinned chest constant entries at 47.65 N (step 3) lie above tau_max / h = 47.64 N and step 9 marks them
# not balanced; these sizes, just below the bound, put the chest frontier back within 2% of it
.venv/bin/mjbalance optimize --model one_link --foot pinned --kind constant --sites chest --directions +1,-1 \
  --sizes 46.8,47.2,47.5 --maxiter 30 --ftol 1e-8 --workers 1 --no-progress --out mjbalance/data/tables/one_link.json
# 12. (three_link's `bursts` section: burst entries made by an optimizer that mjbalance no longer ships; the section
#     stays in the file because the checksum that contact_validity.json pins covers it, and the loader ignores it.
#     A rebuild from scratch leaves it out.)
# 13. pushes to the left (-x) at the head with the knee held stiff (three_link, four_link): one more start, the LQR
#     with the knee's angle weighted 1e7 times the paper's (optimize.stiff_lqr_gains), and the chain starting at that
#     LQR's max. The paper's LQR lets a -x push bend the knee past its stop at once (0.01 rad away at upright), so
#     these chains had stopped near 1 N.s (impulse) and 20 N (constant); --rerun-done runs them again.
for m in three_link four_link; do
  .venv/bin/mjbalance optimize --model "$m" --foot pinned --kind impulse,constant --sites head --directions -1 \
    --resolution 0.01 --maxiter 30 --ftol 1e-8 --lqr-starts 48 --stiff-joints knee --rerun-done --workers 1 \
    --no-progress --out "mjbalance/data/tables/$m.json"
  .venv/bin/mjbalance optimize --model "$m" --foot contact --kind impulse,constant --sites head --directions -1 \
    --resolution 0.05 --maxiter 5 --stiff-joints knee --rerun-done --workers 1 --no-progress \
    --out "mjbalance/data/tables/$m.json"
done
# 14. a differential-evolution start (optimize --de-generations; SciPy's differential_evolution, one batch per
#     generation, around the best of the other starts, stopped once all five cases are balanced; SLSQP then polishes)
#     above the pinned head +x impulse frontiers, where SLSQP from LQR, the previous entry, 96 weighted-LQR starts and
#     the lift had stalled (three_link 16.05 N.s, four_link 16.7 N.s). Sizes already in the file (failed entries of
#     steps 5-10) are kept as they are and not run again. Every model's chain gets it (two_link's and one_link's too),
#     so that Table 1's optimized column has had the same search on every row. Run as listed: the four_link
#     line with 16.8-17.15 read three_link.json before three_link's lines here; it was stopped during 17.3 (no entry).
de_step() {  # MODEL SIZES [more flags: a later flag overrides the defaults here]
  local m=$1 sizes=$2
  shift 2
  .venv/bin/mjbalance optimize --model "$m" --foot pinned --kind impulse --sites head --directions +1 \
    --sizes "$sizes" --maxiter 30 --ftol 1e-8 --de-generations 200 --de-population 200 "$@" \
    --workers 1 --no-progress --out "mjbalance/data/tables/$m.json"
}
de_step three_link 16.5,16.75,16.9,17.05,17.2,17.4
de_step four_link 16.8,16.9,17.05,17.15 --lift-from three_link
de_step three_link 17.28,17.36,17.45,17.55
de_step three_link 17.42,17.48 --start-seed 1
de_step four_link 17.1,17.25,17.36,17.45 --lift-from three_link
de_step two_link 17.5,17.7,17.9,18.2
de_step two_link 18.3,18.5,18.6,18.7,18.84
#     one_link: run with 13.2-13.5 N.s and stopped once 13.2 had failed (617 s; with two gains the evolution had
#     searched the plane); listed with the one size it ran
de_step one_link 13.2
de_step four_link 17.55,17.65,17.8,17.95 --lift-from three_link
de_step three_link 17.39 --de-generations 300 --de-population 400 --start-seed 2
#     entries between four_link's 16.7 and 16.8 N.s, where the max push's grid found sizes (16.725-16.775) that the
#     16.8 entry loses (as step 11)
de_step four_link 16.73,16.76,16.78 --lift-from three_link
# 15. three_link's +x head impulse chain above 17.39 N.s with two more starts (two_link's entries lifted, the knee held
#     by LQR; and the stiff-knee LQR) and start seed 3. The first line asked 17.52, 17.7 and 17.9: 17.9 was
#     already in the file (failed, step 5) and was read back. Then fill-ins where the table controller lost sizes
#     (the entry above each such size had lost it): first on a 0.025 N.s grid from 15 N.s, then on a 0.005 N.s grid
#     from 14 to 18.05 N.s: the sizes `maxpush.balanced_sizes` lost on that grid with the table controller, rounded
#     up to 0.005 N.s, less those already in the file (found by a probe script that is not shipped; the sizes are
#     listed). 18.04 and 18.045 failed, and the second round, which left out sizes already in the file, asked none;
#     the table controller still loses 17.385, 18.04 and 18.045 N.s on that grid (README.md).
de15() { de_step three_link "$1" --de-generations 300 --lift-from two_link --stiff-joints knee --start-seed 3; }
de15 17.52,17.7,17.9
de15 17.75,17.8,17.85,17.92,17.95,18.05
de15 17.08,17.11,17.14,17.38
de15 17.155,17.16,17.165,17.18,17.385,18.04,18.045
# 16. late entries (mjbalance.synthesis.late): constant-push gains for a push that the online controller sees 0-0.1 s late,
#     pinned foot, head, from 0.6 x the constant frontier up to it every 2 N (the default); the oracle and Table 1
#     never use them. Run in this order. The +x chains and two_link's -x chain were made before the cases
#     carried the online controller's joint-limit guard (hence --no-limit-guard here). three_link's -x chain was
#     first run that way too, stopped after 38 N with none of 28-38 N balanced (under the zero-push entry alone the
#     knee passes its stop within 0.05 s), and its records removed; the -x chains of three_link and four_link below
#     were then made with the guard. four_link's -x chain (28-42 N balanced) was not kept: with it the online
#     controller lost more pushes to the left (16-34 N, seeds 1-4: 6 of 76 against 3; compare, seed 0: 22.6 against
#     25.15 N), so its line is not here.
late_step() { .venv/bin/mjbalance late --model "$1" --directions "$2" "${@:3}" --no-progress \
                --out "mjbalance/data/tables/$1.json"; }
late_step two_link +1 --no-limit-guard
late_step two_link -1 --no-limit-guard
late_step three_link +1 --no-limit-guard
late_step four_link +1 --no-limit-guard
late_step three_link -1
# 17. four_link's -x late entries again, at the top of its constant chain only, with the guard: 40, 42
#     and 44 N balanced, 36 and 38 N not. With them the online controller held 38 of 39 constant pushes to the left of
#     16-44 N (13 forces x seeds 0-2), 29 of 39 without (it lost 36-44 N).
late_step four_link -1 --sizes 36,38,40,42,44
# 18. two_link's -x late chain 37-39 N with the zero-push entry on for at most 0.06 s (the online
#     controller's delay there); 38 N was in the file unbalanced from step 16, hence --retry-failed: 37 and 38 N
#     balanced, 39 N not.
late_step two_link -1 --sizes 37,38,39 --start-delays 0,0.03,0.06 --no-limit-guard --retry-failed
echo "all tables done"
