"""The online controller of the paper's Fig. 2: push estimator -> push table -> torque controller.

Per case and control step (``mjbalance.control.estimator.EstimatingController`` does the sensing): the encoder angles
(with
noise) and the torques applied go to the EKF bank, which gives the joint state and the push (site, size,
direction, and whether it is a burst, an impulse or a constant push). The desired state and gains are then looked up
in the push table (``mjbalance.control.table``) and tau = -K (x_hat - x_d), clipped to the torque limits. It never
reads the
true push: the builder ignores the push it is given.

What is looked up, by the estimator's phase:

- ``none`` (no push detected): the table's smallest impulse entry at the head, upright (as the ``table`` controller
  does for a zero push).
- ``burst`` (a push began; impulse or constant not yet known): with ``OnlineConfig.burst_entries`` (off by
  default since the joint-limit guard, measured below) and a table that has **burst entries**
  (``mjbalance.synthesis.burst``;
  shipped for three_link, pinned foot, head, +x), the burst entry at or above the estimated force: gains and a lean
  optimized over both outcomes and the late switch to the right entry; a force above the largest burst entry is
  taken as an impulse (below). Otherwise: while the estimated force is
  within the table's constant frontier (a force the robot could bear for good), the constant entry for that force: a
  constant push is resisted from its first instant, as the oracle does (measured: impulse gains for the first 0.25 s
  of a 30 N push on one_link let the lean run away). Well above the frontier (``IMPULSE_FORCE_FACTOR``) no constant
  push can be balanced, so it is taken as an impulse: the impulse entry for the larger of the impulse delivered so
  far (the running integral of the estimate) and the estimated force times the paper's 0.1 s impulse duration (what
  the burst will deliver if it is an impulse of the paper's kind), so the impulse gains fit from the onset; with the
  predicted choice, the impulse entry at or above that size whose predicted closed loop is best when the push stops
  0.1 s after the burst's start (``PREDICT_BURST_IMPULSE``; session 13).
  A burst still on ``BURST_NOT_IMPULSE_S`` (0.16 s) after its detected start is no impulse of the paper's kind (its
  end would have been seen by then): it gets the uncapped constant entry at the estimate (predicted as a constant
  push) until the estimator declares it constant at 0.3 s. Measured in the limits below (*A burst's first 0.2 s*).
- ``impulse`` (the burst ended within ``impulse_max_s``): the controller chosen for the detected impulse is **held for
  ``hold_s``** (default 2 s, about the time the table's impulse controllers take to bring the robot back upright),
  then the ``none`` controller again. A larger push during the hold takes over; a smaller burst or impulse during
  the hold (the filter's rebound after a large impulse) keeps the held controller.
- ``constant``: the constant entry for the current estimate; it follows the estimate (steps, ramps, reversals)
  while the estimate is confident (``CONFIDENT_STD_N``), else holds its last confident choice.

The site comes from the estimator (the bank's most likely filter); a site without entries (e.g. chest when the
table holds head and hip) uses the nearest site with entries, the size scaled to the same ankle moment. A size beyond
the table's largest entry uses the largest entry (the table itself refuses to extrapolate; the online controller
must still command something) and counts it in ``beyond_table``. For one_link the estimator gives only the moment
F*h; it is looked up as the force at the assumed site (head) with the same moment, which is exact for a rigid link.

**Where the robot rests** (``LIMIT_MARGIN_RAD``, ``OnlineController.rest_target``): every desired state the
controller uses is the one whose closed loop comes to rest, under the push it believes in, at the least-effort
posture with zero ankle torque at least 0.04 rad inside every joint range. Upright entries rest there under no push,
or under a small steady push the filter sees inside the detector's dead band (below 4 N: a -3 N push at four_link's
head otherwise rests the knee past its stop); constant entries under the push they were looked up for.

**Joint-limit guard** (``OnlineConfig.limit_guard``, ``controllers.LimitGuard``; our addition, 15 Dec): on top of the
feedback, a one-sided spring-damper (1000 N.m/rad, looking 0.05 s ahead) that engages only within 0.005 rad of a state
constraint. The rest target keeps where the robot *rests* off the knee's stop; the guard keeps the *transients* off
it: after a small impulse, and while a small push is told from noise, the table's gains on the estimated state swing
three_link's and four_link's knee a few mrad past -0.01 rad (four_link, 2 N.s at the head, 8 draws: 2 held, knee,
0.5-0.7 s; with the guard 8 of 8). ``mjbalance compare`` with and without it (seed 0): four_link +x impulse 1.32 ->
16.53 N.s (0.08 -> 0.99 of the oracle), -x constant 3.24 -> >= 22.6 N (0.16 -> >= 1.1), +x constant 37.8 -> 39.3 N;
three_link +x constant 12.4 -> 23.5 N (0.22 -> 0.42, with its burst entries, then on; without them, now the default,
31.1 N, 0.55); three_link's impulses and one_link's and two_link's rows unchanged (their ranges are far from where
they move). The settings, measured: a band of 0.015 rad, which upright is inside, pushes the knee from the first
instant and cost three_link's +x impulses (15.10 -> 2.31 N.s); 3000 N.m/rad (with that band) lost four_link's 1.35-3
N.s impulses at the ankle instead (4-6 of 8 held). The oracle has no guard: it is the paper's controller as the table
gives it. Given the guard (true state, ``maxpush``), its maxima do not rise: four_link's stay the same (each is its
table's largest balanced entry) and three_link's +x impulse falls (16.05 -> 14.03 N.s), so the guard does not flatter
the ratio.

**Predicted choice** (``OnlineConfig.predict_horizon_s``, ``mjbalance.control.predict``; our addition, 15 Dec). The
table's
constant entries are optimized for a push known from its first instant, the robot upright and at rest. Started 0.03-0.1
s late, from a state the push has already moved, the entry at the estimate can run into a state it does not leave:
two_link, 35 N at the head, the ankle torque held at its limit and the hip stuck near -0.12 rad until it falls after 3
s, while the oracle's same entry, on time, swings the hip through and rests. (The encoder noise acts through that late
and rough start, detection at 3 sigma and the force misjudged by 1-5 N in the first 0.1 s, not through the state
estimate, which is within 1 mrad there: *encoder noise at full ankle torque* below.) So for a constant push, and for a
burst looked up as one, the controller does not take the entry on faith: it simulates candidates from the *estimated*
state, on the filter's pinned model, for ``predict_horizon_s`` (2 s), and takes the one whose closed loop is best
(``predict.best_candidate``): kept balance under the most hypotheses, then under the push staying, then the latest
failure, then the least cost. Candidates: the entry at the estimate, and up to ``PREDICT_CANDIDATES`` balanced constant
entries from ``PREDICT_FLOOR`` x the estimate up, each with the rest target (above) for the estimated force. Hypotheses:
the push stays (constant, at the estimate); during a burst also the push ends 0.1 s after its onset, the controller
switching to the impulse entry ``IMPULSE_END_LAG_S`` after that (when it would see the end), and the impulse entry is a
candidate too. All candidates x hypotheses are one batched ``simulate``. The choice is made again when the estimate
moves by ``RESELECT_FRACTION``, when the last choice was predicted to fall under some hypothesis, and every
``RESELECT_MAX_S`` while the robot moves, never more often than ``RESELECT_MIN_S``. After a detected impulse the held
entry is chosen the same way, among the entry at the estimated size and up to ``PREDICT_CANDIDATES`` impulse entries
spread over the chain, with no push, once per impulse and again while the choice is predicted to fall (the estimated
size is rough: the integral runs until the end is seen). Measured afterwards (``mjbalance.analysis.compare`` with this
step
replaced by the entry at the estimate, seed 0): it does not pay: four_link +1 impulses 16.53 N.s without it against
16.12 with it, two_link -1 impulses 12.14 against 12.05, two_link +1 the same (16.38). The comparison rows below were
measured with it on, so it stays until every row is measured without it. **Sites that disagree**: in a burst's first
periods two filters of the bank can both be sure of opposite directions (two_link, -33 N at the head: at 0.04-0.07 s the
hip's filter, then the likelier, says +33 N, the head's -31 N); a burst is acted on only when no filter with probability
``AGREE_MIN_PROBABILITY`` or more is significantly sure of the other direction. What it fixes and what it does not
(``mjbalance compare``, seed 0) is in the measured limits below. The wait is close to what the encoders allow: an
ideal test tells a -36 N push at two_link's head from the best-matching push at its hip only after 0.06 s at 0.1
degree (1% false alarms, half the time; ``mjbalance detection --model two_link --kind constant --direction -
--size 36 --versus all``: 0.05 s from the chest's). Tried and dropped (session 15): hedging over the disagreeing
filters meanwhile (each filter's push, staying or ending as an impulse, a hypothesis weighted by its probability,
the controller taking its entry 0.03 s later; the candidate most likely to keep balance): two_link, -x constant,
34.5-37 N x 8 encoder-noise seeds, 39 of 48 held against 38 without it, and 14 of 16 -x impulses (10-13.75 N.s x 2
seeds) as without it; over the staying pushes only, 39 of 48 (and 8 of 16 impulses in a first version that took
each filter's estimate at face value). Tried and dropped: judging each candidate also from 4
draws of the filter's covariance (two_link, 45-56 N: no push held that the plain prediction loses, 52 N lost, 2.5x
slower). The predicted closed loops add the joint-limit guard as the controller will
(``OnlineConfig.guard_in_prediction``, on by default; session 13): the guard changes what the table's impulse entries
do near the knee's stop (three_link, +x at the head, with the true state and the push known from its start: with the
guard the entries of 16.05 N.s and up lose their own impulse, without it they hold it), and a prediction without it
can choose an entry that the guarded controller then loses.

**The end of an impulse** (``estimate.SiteFilter.end_test``; session 13). After an impulse ends the filter still
believes in the push until the estimator sees the end, and meanwhile puts the difference into its velocities.
three_link, 14 N.s at the head, 0.001 degree encoders: the push ends at 0.10 s, the hip's estimate is 1.6 mrad and 0.5
rad/s off at 0.12 s, the knee torque is driven to its limit the wrong way and the knee is at its stop at 0.14 s, while
the oracle's entry recovers the same impulse. The end test sees the end 0.02 s after it there, and the online
controller then holds 13-17 N.s on a 0.5 N.s grid under 4 seeds of 0.001 degree noise (35 of 36; 14 N.s was lost under
all four without it). With 0.1 degree noise the gain is smaller: on 8 sizes from 0.72 to 0.99 of the oracle's max x 4
seeds for each impulse row of two_link, three_link and four_link, 141 of 192 held with the end test, 133 without, 144
with the end test and the guard in the prediction (a probe, not shipped).

**Late entries** (``OnlineConfig.late_entries``, ``mjbalance.synthesis.late``; our addition, 15 Dec). Where the table
has them,
the predicted choice of a constant push (or a burst looked up as one) also weighs the late entries from
``PREDICT_FLOOR`` to ``LATE_CEILING`` x the estimate: gains optimized for the push acting from t = 0 while the
zero-push entry stays on for 0, 0.03, 0.06 or 0.1 s, the delay this controller needs to tell a push from noise. They
do not replace the table's entries: the oracle, ``maxpush`` and ``table1`` never read them. During a burst they
are candidates only while the estimated force is within the constant frontier (``LATE_BURST_FRONTIER``). Measured
below (*A late start near the constant frontier*).

**The noise at rest** (``mjbalance.control.noise``, ``NOISE_COST``, ``HOLD_SETTLED_RAD``; session 14). The predicted
choice
starts from one estimated state and cannot see how much a gain set shakes the robot under the encoder noise once it is
back at rest, and the table's entries differ there by a factor of several: the stationary closed loop of plant,
steady-state Kalman filter and gains gives four_link, 30 N to the left at the head, a knee RMS speed of 0.13 rad/s
with the 34.6 N entry and 0.03 with the 39.8 N one (the rest test allows 0.1; the simulated runs shook at 0.12-0.13
and 0.03), and two of its late entries are not stable at rest with the filter in the loop. Near rest under a known
constant push (within ``NEAR_REST_RAD`` and ``NEAR_REST_RAD_S``), and once during an impulse's hold when the robot is
back within ``HOLD_SETTLED_RAD`` of upright (the zero-push entry then among the candidates), each candidate's
predicted cost gets the noise's expected share over the horizon, and loops not stable at rest rank after the others
that keep balance as well. Before it, the constant choice, predicted again every ``RESELECT_MAX_S``, flipped among the
entries on the noise in its starting state (four_link, -25.18 N, seed 1: 13 switches in 6 s, not at rest at the end),
and four_link's largest +x impulse entries (17.1 N.s and up; 0.25-0.37 rad/s at rest) held to the end of the hold
shook until the torques alternated and grew (17.5 N.s, seed 2: a fall 2 s after the push).

**Impulse recoveries** (session 14). Four changes to how a burst taken as an impulse and its hold are predicted:
the push is dated from the period before it was first seen (``BURST_ONSET_LEAD_S``) or from a blip just before it
(``BLIP_MERGE_S``), so the hypothesis that it stops 0.1 s after its start does not over-deliver it; the hold's
candidates include the gains the burst was resisted with (``HOLD_KEEPS_BURST_GAINS``); and where no candidate keeps
balance with the joint-limit guard but one does without it, that one runs unguarded until its hold ends
(``UNGUARDED_IMPULSE``). Probe (8 sizes from 0.72 to 0.99 of the oracle's max x 4 encoder-noise seeds, each impulse
row of two_link, three_link and four_link, +x then -x; before the hold was kept through a blip, ``choose``): 26, 22,
27 and 25, 30, 29 of 32 held (159 of 192); with the four off 24, 19, 25 and 25, 31, 29 (153, the count of session 13).
The unguarded rule never fired where it was counted (``unguarded_choices``: 8 sizes from 0.1 to 0.65 of the max, each
row, and from 0.72 to 0.99 for three_link +x, 4 seeds each); it stays because the comparison was measured with it.

**Measured limits** (pinned foot, head pushes, 0.1 degree encoder noise, seed 0; these explain the ratios below 0.9
that ``mjbalance compare`` reports; the first and *small impulses* are mostly fixed by the rest target and the
joint-limit guard, and burst entries are off by default; the predicted choice narrows the *late start*; no setting
here fixes the others):

- *Encoder noise near the knee stop* (three_link, four_link; mostly fixed on 15 Dec). Upright is 0.01 rad from the
  knee's lower limit, and the gains' closed loop has a lightly damped knee mode (10 Hz, |lambda| = 0.90 per period)
  that the estimate's error excites. Before the rest target and ``SIGNIFICANT_SIGMA_LINKS``, the online controller
  fell at no push in 4 of 16 runs (three_link, 6 s) and in every one of 48 (four_link, after 2-4 s, with the
  then desired state clipped into the ranges). Now (0.01 N, 48 draws, 6 s) three_link holds 47 of 48 (one knee
  fall at 0.18 s, while the 60 N force prior is learnt) and four_link 48 of 48. A small push still ends some runs: a 5 N
  constant push to -x at four_link's head 2 of 6 (knee, 0.2-0.4 s, while the filter tells the push from noise).
  With the joint-limit guard, 3.3, 4 and 5 N there hold 6, 4 and 6 of 6 (the two 4 N misses are not at rest at
  6 s: 4 N is the estimator's dead band, so the push flickers in and out of view).
- *Burst entries* (15 Dec, ``mjbalance.synthesis.burst``; shipped for three_link, pinned, head, +x). ``mjbalance compare
  --models three_link --directions +1`` (seed 0, with the estimator's replay): impulse 15.10 N.s (0.94 of the
  oracle), constant 12.39 N (0.22); without them 2.98 N.s (0.19) and 31.11 N (0.55). They fix the
  small impulses below (2, 3, 5, 8 N.s: 8 of 8 draws each, against 4, 6, 7, 8 of 8 without), and cost the constant
  pushes: above the largest entry (25 N) a burst is taken as an impulse, and 20 and 25 N held 7 and 1 of 8 draws
  (the burst entries were optimized on the true state and two white-noise copies of it; the estimate's error is
  correlated). No entry above 25 N holds both outcomes of its force through the detection delay (30, 35 N: hip).
  four_link's chain (5-35 N) lowered its +x maxima (impulse 8.27 N.s, constant 30.1 N) and is not shipped.
  **With the joint-limit guard they are no longer worth it**, so ``OnlineConfig.burst_entries`` is off by default
  (``mjbalance compare --burst-entries`` turns them on): three_link +x with the guard, with and without them,
  impulse 15.10 and 15.20 N.s (0.94, 0.95), constant 23.52 and 31.11 N (0.42, 0.55). The guard fixes the small
  impulses they were made for. With the guard, four_link's chains (+x 5-35 N, -x 5-20 N, not shipped) were not
  measured again.
- *Small impulses are resisted as constant pushes* (three_link, four_link, +1, without burst entries and without the
  joint-limit guard, which now keeps them: four_link 1.35, 2 and 3 N.s, 6 of 6 draws each; about 1-7 N.s, whose 0.1 s
  force is below ``IMPULSE_FORCE_FACTOR`` x the constant frontier; 0 of 3 balanced at 1, 3 N.s, three_link). During
  the burst the constant entry leans into the push and bends the knee (0.15 rad at 3 N.s; the oracle's impulse entry:
  0.03 rad). The push's end is seen late (the jump test: 0.06 s after a 30 N burst, 0.12 s after a 10 N one), and the
  lean meanwhile pushes the robot itself. From the state at the detected end, every upright controller *with the true
  state* (impulse entries of 4.55 and 16.5 N.s, the zero-push entry, upright LQR, the constant entry's gains aimed
  upright) drives the knee past -0.01 rad: the fall is sealed before the desired state returns upright, so smoothing
  that switch cannot help. The alternatives, measured on three_link, lose constant pushes instead:
  ``burst_as="impulse"`` (also with ``impulse_max_s`` 0.15 or 0.2 s) fails 30-52 N (+1) and 5-19 N (-1) (without the
  lean a constant -1 push hyperextends the knee past its stop); impulse gains with the lean's desired state, the lean
  ramped in over 0.1 or 0.2 s, a 3-period jump window, and a force-variance floor during bursts did not help. Measured
  again on 15 Dec with the rest target and 3 sigma (three_link, 16 or 8 draws, 6 s): as constant, 2 and 3 N.s held 3
  and 2 of 16; with ``burst_as="impulse"`` 1-8 N.s held 16 of 16 each, but 30, 40, 50 N constant pushes 0 of 16 (ankle
  or hip, 0.6-0.8 s), and so did impulse gains for only the first 0.1, 0.15 or 0.2 s of the burst (0 of 8 at 30 N).
  Upright LQR during the burst, or LQR or the zero-push entry after it, did worse. The lag is what kills: with the
  *true state* and the kind known, the constant entry until the push's true end (0.1 s) and the impulse entry after it
  keeps 2 and 3 N.s; switching 0.03 s later (about the soonest the end can be seen) loses 2, 3 and 5 N.s. And no fixed
  burst controller serves both kinds through a 0.04 s lag: with the true state, switching at 0.14 s to the right entry
  for the kind, the constant entry's gains with its lean scaled by 0, 0.25, 0.5, 0.75, 1 (or the impulse entry's gains
  with it) lose some of 20-50 N constant pushes or 2-5 N.s impulses at every scale (three_link, +1).
- *Constant entries that a short delay breaks* (three_link, +1, 31-37 N). The table's entries near 35 N hold
  their push from t = 0 but not after a 0.03 s delay: with the true state and the true push, the zero-push entry
  for 0.03 s and then the 35 N entry falls (hip, 0.95 s), while without the delay it holds. The online controller
  needs about that long to tell the push from noise, and loses 35 N (0 of 8 runs) while it holds 45 N (6 of 8).
- *Jitter at rest under the stiff-knee entries* (four_link, -1 constant; 15 Dec). The pushes to the left on
  three_link and four_link got entries started from a stiff-knee LQR (``optimize.stiff_lqr_gains``; knee angle gains
  near 1,400 N.m/rad), and the oracle's maxima rose (``mjbalance compare``, seed 0: three_link 13.23 N.s and 44.7 N,
  four_link 16.08 N.s and 45.8 N); the online maxima rose less (10.11 and 14.05 N.s, 38.79 and 25.15 N). four_link's
  25.15 N is set by a rare miss: at 25.18 N, 3 of 30 encoder-noise draws end *not at rest* (the robot holds its lean,
  but knee and hip swing at up to 0.4 rad/s in bursts), and none of 30 with 0.05 or 0.02 degree of noise; 30 and 35 N
  held 6 of 6 draws, 40 N 3 of 6. three_link's -1 impulses: 9, 10.5, 11.5 and 12.5 N.s held 6, 3, 5 and 4 of 6
  draws; in a traced miss (10.5 N.s) the knee torque alternates between about +210 and -245 N.m from one period to
  the next from the burst's start (knee speed +-5 to 9 rad/s), a false second burst follows at 0.27 s, and the knee
  reaches its stop at 0.75 s: the stiff entries' large knee gains acting on the estimated state (the velocities are
  not measured). Entries optimized on noisy copies of the state, as the burst entries were, are the likely remedy;
  not tried. With ``--draws 3`` (all must recover) the -1 rows read three_link 12.45 N.s (0.94) and 37.15 N (0.83),
  four_link 6.18 N.s (0.38, a miss at 6.19) and 27.17 N (0.59): a batch's draws depend on its composition, so where
  misses are rare the rows measure where the first one falls on the 1% grid.
- *A late start near the constant frontier* (two_link, three_link, four_link, +1 constant; 15 Dec). Without the
  predicted choice the online maxima were 33.1, 31.1 and 39.3 N (0.55, 0.55, 0.66 of the oracle). The cause is not the
  state estimate during the fall (within 1 mrad and 0.03 rad/s, two_link, 40 N) but the start: the table's entry, begun
  0.03-0.1 s late and with the force misjudged by a few newtons in the first 0.1 s, runs into a saturated-ankle state it
  does not leave (35 N: the hip stuck near -0.12 rad, a fall after 3 s; 40 N: the hip flexing on to its limit).
  Noise-free encoders (measured before, without the predicted choice) held 36, 40 and 45 N; with it, one draw each,
  noise-free encoders hold 52-58 N and 0.02 degree 52 and 54 N (56 N falls). With the true state and the true push, the
  zero-push entry for a delay d and then the entry at the push (two_link): 35 and 45 N hold up to d = 0.05 s, 40 and 50
  N up to 0.03 s, and 54, 56 and 60 N fail already at d = 0.02 s: near the frontier the entries need the push within one
  control period. With the predicted choice (``mjbalance compare``, seed 0, all rows): two_link 49.7 N (0.825),
  three_link 47.0 N (0.83), four_link 47.6 N (0.80); and two_link's -1 constant pushes 31.0 N (0.76, before 30.5; 33.8 N
  since *A burst's first 0.2 s*). Measured on single pushes before the full comparison, the gains of larger entries
  alone (the entry at 1.3 x the estimate, rest target at the estimate) held two_link 35-50 N, and all entries from 0.9 x
  the estimate up as candidates with the burst's constant lookup uncapped held 54 N in 2 of 2 draws and 56 N in 1 of 2;
  the cap (below) stays for the impulses' sake. Judging the candidates also from draws of the filter's covariance did
  not help (above). The rest of the gap was the entries' own: they were not optimized for a push seen late (cases that
  start under the zero-push entry). The late entries are (above). With two_link's alone (+1, 38-60 N every 2 N, 60.2 N
  not balanced), ``mjbalance compare --models two_link --kinds constant --directions +1`` (seed 0) gave 59.97 N
  (0.996 of the oracle's 60.2 N; 49.67 N without them). With the shipped late entries (``mjbalance compare``, all
  rows, seed 0, inside ``mjbalance report``): two_link 59.97 N (0.996), three_link 59.39 N (1.05: the online controller
  holds pushes above the oracle's 56.5 N, with late entries up to 54 N and the rest target at the estimate), four_link
  56.0 N (0.94; its late entries stop at 52 N, 54-59.5 N not balanced); two_link's -1 constant pushes 33.77 -> 35.26 N
  (0.87; late entries 26-36 N, 38-40.63 N not balanced); with three_link's -1 late entries (28-40 N, made with the
  joint-limit guard in the cases) its -1 constant pushes 38.79 -> 41.25 N (0.92). four_link's -1 late entries were
  made and dropped: 22.6 against 25.15 N, and 6 against 3 of 76 pushes of 16-34 N lost (seeds 1-4). Measured for one
  impulse row only: three_link +1 reads
  15.00 N.s without them (``--no-late-entries``) and 15.11 with them, both below the 16.26 N.s measured with the table
  before step 15 of ``generate.sh`` and within the draw-to-draw spread (README).
- *A burst's first 0.2 s* (two_link, -1; 15 Dec). two_link, -36 N constant at the head, seed 0: 0.04 s after the burst's
  start the bank's likeliest filter changed from the head's (-40 N) to the hip's (+40 +/- 4 N). The detector took that
  for the swing through zero that ends a burst, called it a 2 N.s impulse and started a new burst 0.03 s later;
  meanwhile the controller held the impulse entry (+2 to +15 N.m at the ankle, the wrong way), and the new burst was
  hedged between the impulse and the constant push (the impulse entry chosen) until it was declared constant 0.3 s after
  its late start. The oracle's entry puts -50 N.m on the ankle from t = 0 and leans into the push; by 0.19 s the online
  ankle was 0.024 rad and 0.13 rad/s behind it, and it fell at 1.1 s. Two changes: the detector no longer ends a burst
  on a swing that only a change of site makes (``estimate.PushDetector.update``), and a burst on for
  ``BURST_NOT_IMPULSE_S`` gets the uncapped constant entry. ``mjbalance compare --models two_link`` (seed 0), before /
  both / the detector rule alone: +1 impulses 16.38 / 16.27 / 16.27 N.s (0.94, 0.935), -1 impulses 12.05 / 12.39 / 12.39
  N.s (0.868 -> 0.892), +1 constant 49.67 N all three, -1 constant 31.04 / 33.77 / 32.78 N (0.764 -> 0.831); one_link,
  three_link and four_link rows the same to the digit. Seed 1 (-1 only): impulses 12.90 N.s with and without, constant
  34.02 against 31.04 N. But the comparison runs one draw per size, and with 6 draws per size (a probe, seed 0, run
  alternately with the code before) the rules change little: -1 constant 32, 34, 36 N held 6, 3, 2 of 6 with and without
  them; -1 impulses 12, 12.5, 13 N.s 6, 2, 1 of 6 with and 6, 2, 2 without. So the comparison's gains are within the
  draw-to-draw spread; the rules stay because they fix what the trace showed. Tried and dropped: keeping the burst's
  controller once acted on, while the estimate is no longer significant or has the other sign: no two_link row changed,
  and one_link's -1 constant pushes fell from 32.09 to 20.13 N (one_link acts on 0.5 sigma, and its first estimates may
  have the wrong sign); keeping it only while the sites disagree or another site's filter reads the other way: no row of
  any model changed. What is left of two_link's -1 impulse gap is encoder noise during the burst (the torques alternate
  from one period to the next where the oracle's are smooth): 12.2-13.8 N.s (5 sizes, one draw each) hold 5 of 5 with
  0.001 and 0.02 degree of noise, 3 of 5 with 0.05 degree (a probe, not shipped).
- *Constant entries near the frontier, used for a burst* (two_link, +1). The tables of 14 Dec 19:30 UTC carry
  two_link's constant frontier from 46 to 60.2 N (generate.sh steps 5-6). A burst of up to 1.5 x the frontier is
  now resisted with those entries, which lean far into a push that stays: a 5 N.s impulse (a 50 N burst) looked up
  with the 52 N entry, and an 8 N.s one with the 55 N entry, fall (removing the entries above 50 N keeps both); the
  online max for +1 impulses fell from 14.36 N.s (0.96 of the oracle, old tables) to 4.52 N.s (0.26).
  ``burst_constant_cap`` caps the burst's constant lookup at a fraction of the frontier. Under the last stop's
  rules 0.65 brought two_link's +1 impulses to 0.70 of the oracle but cost +1 constant pushes. Measured again on
  15 Dec with the rest target (``mjbalance compare --models M --burst-constant-cap C --json``, every row of every
  model): 0.8 changes nothing; 0.65 raises two_link's +1 impulses from 5.74 to 13.40 N.s (0.33 -> 0.77 of the
  oracle) and four_link's from 7.35 to 8.99 N.s (+1) and from 2.11 to >= 4.45 N.s (-1, the grid's top), and leaves
  every other row (one_link, three_link, all constant pushes) the same to the digit. So the default is now
  ``BURST_CONSTANT_CAP`` = 0.65.
- *one_link constant pushes* need full ankle torque at once (the oracle reaches tau_max/h = 38.05 N). With zero
  torque for a delay d and then the oracle's entry (full information), the largest balanced push is 0.968, 0.937,
  0.906, 0.877, 0.849, 0.821 of tau_max/h for d = 0.01 ... 0.06 s: 90% needs full torque within 0.03 s. By then a
  34.5 N push has moved the body 0.66 mrad (0.38 of one encoder's noise), and a least-squares fit of the push to
  all angles so far reaches 0.47 standard deviations at 0.03 s, 0.9 at 0.04 s, 2.2 at 0.06 s: acting that early
  means acting on an estimate that noise alone exceeds (either sign) with probability 0.6. Measured online at
  34.5 N: 0 of 6 (each sign); 30-33 N: 1-5 of 6. ``mjbalance.analysis.detection`` makes this exact (``mjbalance
  detection
  --model one_link --kind constant``): 90% of the bound (34.25 N) needs the hardest brake from 0.032 s (closed form
  ln(tau_max / F h) / sqrt(m g c / I)), when even an ideal detector (the push known but for the noise) has d' = 0.41,
  so to see it by then half the time it must raise false alarms on 34% of its decisions; braking once it sees the
  push at 1% false alarms recovers at most 30.23 N (0.79). ``mjbalance compare`` prints that max for one_link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from mjbalance import constants as C
from mjbalance.control.estimating import EstimatingController
from mjbalance.control.estimator import EstimatorConfig, PushEstimate, pinned_model
from mjbalance.control.feedback import LimitGuard, register
from mjbalance.control.noise import RestLoop, cost_rate, rest_loop
from mjbalance.control.predict import Candidate, Hypothesis, best_candidate, predict
from mjbalance.core.equilibrium import cached_equilibrium_posture, equilibrium_posture, rest_desired_state
from mjbalance.core.models import BalanceModel
from mjbalance.core.pushes import Push
from mjbalance.errors import MjBalanceError, TableError
from mjbalance.synthesis.burst import burst_desired_state

IMPULSE_FORCE_FACTOR = 1.5
"""During a burst, an estimated force up to this multiple of the table's constant frontier is still treated as a
constant push (the entry at the frontier): the estimate overshoots the true force by 10-25% in its first 0.1 s
(measured on one_link, 34 N), while impulses of the table's sizes push with 40-190 N, several times the frontier."""


SIGNIFICANT_SIGMA = 0.5
"""one_link: during a burst the estimate is acted on only once it is this many standard deviations from zero. In the
first 0.05 s the force's prior uncertainty (60 N) dominates, and acting on a noise-made estimate of the wrong sign
put the full ankle torque the wrong way (measured: one_link, 30 N, 5 falls in 32 encoder-noise draws; with 0, 0.5,
1.5 sigma: 13, 15, 13 of 16 balanced at 30 N and 7, 7, 1 of 16 at 32 N). One encoder must see a constant push at
once (one_link's limit in the module docstring), so one_link acts on weak evidence."""

SIGNIFICANT_SIGMA_LINKS = 3.0
"""Two links and more: a burst is acted on only at this many standard deviations. Their encoders pin the force down
within 0.05-0.1 s (a 30 N push at three_link's head: 30.1 +/- 1.4 N after 0.08 s), but in the first periods the
prior's 60 N standard deviation turns encoder noise into estimates of tens of newtons, and at 0.5 sigma the
controller leaned into them. Measured (three_link, rest target on, 16 encoder-noise draws, 6 s, +1 at the head):
constant 1, 2, 3, 5 N balanced 13, 12, 14, 15 of 16 at 0.5 sigma and 16 of 16 each at 3 sigma; at no push 45 of 48
at 0.5 sigma, 47 at 3."""


AGREE_MIN_PROBABILITY = 0.05
"""A burst is acted on only when no filter of the bank with at least this posterior probability is significantly
(``SIGNIFICANT_SIGMA_LINKS``) sure of the other direction (``OnlineController._sites_agree``)."""

BURST_CONSTANT_CAP = 0.65
"""Default ``OnlineConfig.burst_constant_cap``: a burst is looked up as a constant push of at most this fraction of
the table's constant frontier (the entries near the frontier lean far into a push that may be an impulse; the
measurements are in the module docstring)."""

PREDICT_HORIZON_S = 2.0
"""Default ``OnlineConfig.predict_horizon_s``: how far ahead the candidate controllers are simulated
(``mjbalance.control.predict``; module docstring, "Predicted choice"). 2 s covers the lean and the saturated-ankle phase
in which the table's entries, started late, fall (two_link, 35-60 N: at 0.7-1.7 s)."""

PREDICT_CANDIDATES = 8
"""At most this many table entries are predicted per choice: the entry at the estimate, the largest eligible
one and entries evenly spread between them in size (the entry nearest each of evenly spaced sizes; by their order
in the table, four_link's chain, dense near its frontier, gave 5 of 8 candidates at 16.7 N.s and above)."""

PREDICT_FLOOR = 0.9
"""Candidate entries start at this fraction of the estimated size (an entry just below the estimate may hold it
better from the state reached; the estimate itself is uncertain by a few percent)."""

LATE_CEILING = 1.5
"""Late entries (``mjbalance.synthesis.late``) are candidates only up to this multiple of the estimated force. Without
the cap,
small pushes to the left were lost more often (a probe, 17 forces of 4-12 N x 4 encoder-noise seeds, seed 0 and
2-4: four_link 5 of 68 lost with its late entries of 28-42 N as candidates, 1 of 68 without; three_link 3 and 1)."""

LATE_BURST_FRONTIER = True
"""During a burst the late entries are candidates only while the estimated force is within the table's constant
frontier (a push the robot could bear for good). Above it the burst is more likely an impulse, and the late entries,
which lean into a push that stays, lost small impulses: three_link, +x at the head, 5-7.5 N.s (a 50-75 N burst) x 8
encoder-noise seeds, 40 of 48 held with them as candidates, 43 of 48 with this rule, 48 of 48 with no late entries
at all; the +x constant pushes of 48-56 N (3 seeds) held 12 and 13 of 15 (three_link) and 15 and 15 (four_link) with
and without the rule (a probe, session 13)."""
PREDICT_BURST_IMPULSE = True
"""A burst taken as an impulse gets the impulse entry whose predicted closed loop is best
(``OnlineController._predicted_burst_impulse``), not the entry at the projected size unpredicted."""

BURST_IMPULSE_FLOOR = 1.0
"""The candidates of a burst taken as an impulse are the impulse entries of at least this multiple of the projected
impulse. Measured (probe, 8 sizes from 0.72 to 0.99 of the oracle's max x 4 encoder-noise seeds, each impulse row of
two_link, three_link and four_link): 153 of 192 held with 1.0 (the same count before and after ``LATE_BURST_FRONTIER``
and four_link's -x late entries), 148 with ``PREDICT_FLOOR`` (0.9; two_link -x 22 against 25 of 32) and 144 without
the prediction (``PREDICT_BURST_IMPULSE`` off; both before them); on 8 sizes from 0.1 to 0.65 of the oracle's max,
191 of 192 with 1.0 (after them)."""

NOISE_COST = True
"""A known constant push's candidates are also ranked by the encoder noise's expected share of their cost at rest
(``mjbalance.control.noise``; session 14): the prediction starts from one estimated state and does not see how much each
gain set shakes the robot at rest under the noise, and the table's entries differ there by a factor of several."""

NEAR_REST_RAD = 0.05
NEAR_REST_RAD_S = 0.5
"""...once the estimated state is within 0.05 rad of the rest posture and every joint slower than 0.5 rad/s (the
noise's own jitter reaches 0.4 rad/s). Earlier, in the recovery itself, the linearization at rest says little, and
a switch of gains on it lost a push that the choice without it holds (four_link, -42 N at the head, seed 1: hip)."""

HOLD_SETTLED_RAD = 0.15
"""During an impulse's hold, once the estimated state is this close to upright's rest (and every joint slower than
``NEAR_REST_RAD_S``), the held controller is chosen once more, the zero-push entry among the candidates and the
noise's share of the cost counted: the table's largest impulse entries bring the robot back but shake it under the
noise (four_link, +x: the entries of 17.1 N.s and up, 0.25-0.37 rad/s RMS at the knee or hip at rest, against 0.04
for the zero-push entry), and one traced run (17.5 N.s, seed 2) fell 2 s after the push, the torques alternating and
growing from period to period while the robot was back within 0.13 rad of upright."""

DOOMED_RETRY = True
DOOMED_SIGMAS = 2.0
DOOMED_FLOOR = 0.8
"""When no candidate is predicted to hold the push staying at the estimated force, the choice is predicted once more
for the smallest force the estimate allows (``DOOMED_SIGMAS`` standard deviations below it, not below
``DOOMED_FLOOR`` x it) and that choice is taken if some candidate holds the push there: in a burst's first periods
the estimate overshoots (two_link, -36 N at the head, seed 0: -40.8 +/- 3.8 N at 0.06 s, above every entry's reach,
-35.5 +/- 0.9 N at 0.12 s), and a choice made for a push that nothing holds drifts the robot where the true one is
lost too."""

UNGUARDED_IMPULSE = True
"""An impulse's recovery (the burst taken as an impulse, and the held impulse) where no candidate is predicted to
keep balance with the joint-limit guard, but one is without it, gets that one and runs without the guard until the
hold ends: the guard keeps noise-driven transients off the knee's stop, but it also bends the table's largest
impulse recoveries (three_link, +x, the true state and the push known from its start: with the guard the entries of
16.05 N.s and up lose their own impulse, without it they hold it). Where counted it never fired (module docstring,
*Impulse recoveries*): the online controller's impulse choices there had a guarded candidate predicted to hold."""

BURST_ONSET_LEAD_S = C.CONTROL_PERIOD_S
"""The impulse hypotheses date a burst's start this long before the period that first saw it (the push began after
the last period that saw none). Dated at the detection itself, a 16.5 N.s impulse at three_link's head (165 N,
first seen at 0.01 s) was predicted to deliver 1.65 N.s more than it does, past every entry's reach, and every
candidate was predicted to fall (seed 0)."""

HOLD_KEEPS_BURST_GAINS = True
"""The held impulse's candidates include the gains the burst was resisted with (``_predicted_burst_impulse``): from
the state at the detected end, the chain's entries spread over its sizes can all be predicted to fall where the
burst's own choice recovers (three_link, 16.5 N.s at the head, seed 0: the burst's entry kept, the others falling
within 0.03-0.8 s), and the choice then fell back on the latest failure."""

BLIP_MERGE_S = 0.05
"""A burst that began within this long after the estimator left ``none`` (a blip before it: the wrong site's
filter in the first periods, booked as a tiny impulse) is dated from that first departure in the impulse hypotheses:
three_link, 16 N.s at the head, seed 0: seen at 0.01 s, a 0.28 N.s blip ended at 0.04 s and the burst was detected
again at 0.05 s; dated from 0.05 s, the push was predicted to go on to 0.15 s and every candidate to fall."""

KEEP_SAFE_IN_RECOVERY = True
"""During a known constant push's recovery (not yet near rest), the choice predicted again keeps the gains in use
while they are predicted to keep balance as well as any other candidate: a lower predicted cost alone does not
replace them (``predict.best_candidate``'s ``keep``). Traced: four_link, -40.29 N, seed 0, at 0.62 s the choice
switched on cost alone (143.6 against 157.9, both predicted to hold) and the robot fell 0.1 s later."""

IMPULSE_END_LAG_S = 0.06
"""How long after an impulse's end the estimator sees it (the jump test, measured after a 30 N burst; 0.12 s after a
10 N one): the predicted impulse hypothesis switches to the impulse entry then, as the controller will."""

BURST_NOT_IMPULSE_S = C.IMPULSE_DURATION_S + IMPULSE_END_LAG_S
"""A burst still on this long after its detected start is no impulse of the paper's kind (0.1 s; its end would have
been seen ``IMPULSE_END_LAG_S`` after it): from then on it is looked up as the constant push it will be declared at
``EstimatorConfig.impulse_max_s`` (0.3 s), without the burst's cap and the impulse hypothesis."""

RESELECT_FRACTION = 0.03
"""The choice is predicted again when the estimated force moved by more than this fraction since the last one..."""

RESELECT_MIN_S = 0.05
"""...and at least this long after it (the estimate settles within 0.1-0.3 s; each choice is one batch)."""

RESELECT_MAX_S = 0.1
"""...and, while the robot moves (a joint faster than ``RESELECT_MOVING_RAD_S``), at least this often: a prediction
from an early estimate can be wrong, and the state it leads to shows it."""

RESELECT_MOVING_RAD_S = 0.05
"""Joint speed (estimated) above which the robot is not at rest for ``RESELECT_MAX_S``."""

REST_FORCE_STEP_N = 0.25
"""A small push seen while no push is detected (inside the estimator's dead band) moves the rest target
(``OnlineController.rest_target``) in steps of this force, so the rest postures are solved once per step."""

LIMIT_MARGIN_RAD = C.REST_MARGIN_RAD
"""Default ``OnlineConfig.limit_margin_rad``: where the closed loop comes to rest, at least this far inside every
joint range. The table's upright desired state puts three_link's and four_link's knee 0.01 rad from its range. The
oracle (true state) holds it; the online controller, acting on an estimate with a few mrad of encoder noise, pushes
the knee past it (leaving a range is a failure). So every looked-up x_d is replaced by
``OnlineController.rest_target``: the desired state whose closed loop comes to rest, under the push the controller
believes in, at the least-effort posture with zero ankle torque at least this far inside every range
(``equilibrium.equilibrium_posture``). Where no such posture exists the table's x_d is kept.

Clipping x_d into the ranges instead (what this package did before) moves the *target*, not the rest point: with
-K (x - x_d) a non-equilibrium x_d settles elsewhere, and for four_link's zero-push gains the closed loop then rests
with the knee at -0.0086 rad, 1.4 mrad from its stop. Measured at zero push (0.01 N), 48 encoder-noise draws, 6 s,
0.1 degree, 3 sigma: clipped, three_link 27 and four_link 0 of 48 balanced (knee, after 2-4 s); with the rest
target, 47 and 48. Where upright is already that far inside (one_link, two_link) nothing changes at no push."""


CONFIDENT_STD_FRACTION = 0.2
CONFIDENT_STD_N = 2.0
"""During a constant push the controller follows the estimate only while its standard deviation is below
0.2 |F| + 2 N; after a detected change the variance is raised and the estimate swings for about 0.1 s (measured
on one_link, 15 -> 30 N: +47 N then -47 N), so meanwhile the last confident choice is held."""


@dataclass(frozen=True)
class OnlineConfig:
    """The online controller's own settings (the estimator's are in ``EstimatorConfig``).

    Attributes:
        hold_s: how long the controller chosen for a detected impulse is held after the impulse ended.
        seed: seed of the encoder noise.
        burst_as: what a burst (kind not yet known) is looked up as: ``constant`` (below 1.5x the frontier, the
            default) or ``impulse`` (always the projected impulse).
        burst_constant_cap: a burst's constant lookup uses at most this fraction of the constant frontier
            (``BURST_CONSTANT_CAP``; 1: no cap; see the measured limits in the module docstring).
        limit_margin_rad: every desired state is replaced by the one whose closed loop rests at least this far
            inside every joint range under the believed push (``LIMIT_MARGIN_RAD``, ``rest_target``; 0: rests may
            touch a range).
        burst_entries: during a burst, use the table's burst entries (``mjbalance.synthesis.burst``) where it has them:
        the
            entry at or above the estimated force, and above the largest the burst taken as an impulse. False (the
            default; measured in the module docstring) or a table without them: ``burst_as`` and
            ``burst_constant_cap`` decide.
        limit_guard: added to the feedback on the estimated state (``controllers.LimitGuard``; module docstring,
            "Joint-limit guard"); None: the feedback alone.
        predict_horizon_s: a constant push or a burst looked up as one is given the table entry that its predicted
            closed loop, from the estimated state, shows best (``mjbalance.control.predict``; module docstring,
            "Predicted choice"), simulated this far ahead; 0: the entry at the estimate, unpredicted.
        late_entries: the predicted choice also weighs the table's late entries (``mjbalance.synthesis.late``:
        constant-push
            gains optimized for a push seen up to 0.1 s late) at or above ``PREDICT_FLOOR`` x the estimate, where the
            table has them; False: the table's constant entries only.
        guard_in_prediction: the predicted choice's simulations add ``limit_guard`` as the controller will (module
            docstring, "Predicted choice"); False: the candidates' feedback alone.
    """

    hold_s: float = 2.0
    seed: int = 0
    burst_as: str = "constant"
    burst_constant_cap: float = BURST_CONSTANT_CAP
    limit_margin_rad: float = LIMIT_MARGIN_RAD
    burst_entries: bool = False
    limit_guard: LimitGuard | None = LimitGuard()
    predict_horizon_s: float = PREDICT_HORIZON_S
    late_entries: bool = True
    guard_in_prediction: bool = True

    def __post_init__(self) -> None:
        if not math.isfinite(self.hold_s) or self.hold_s < 0:
            raise MjBalanceError(f"online hold_s must be a finite number >= 0, got {self.hold_s!r}")
        if self.burst_as not in ("constant", "impulse"):
            raise MjBalanceError(f"online burst_as must be constant or impulse, got {self.burst_as!r}")
        if not (math.isfinite(self.limit_margin_rad) and 0 <= self.limit_margin_rad < 0.5):
            raise MjBalanceError(f"online limit_margin_rad must be in [0, 0.5), got {self.limit_margin_rad!r}")
        if self.limit_guard is not None and not isinstance(self.limit_guard, LimitGuard):
            raise MjBalanceError(
                f"online limit_guard must be a controllers.LimitGuard or None, got {self.limit_guard!r}"
            )
        if not (math.isfinite(self.predict_horizon_s) and 0 <= self.predict_horizon_s <= 10):
            raise MjBalanceError(
                f"online predict_horizon_s must be in [0, 10] s (0: no prediction), got {self.predict_horizon_s!r}"
            )
        if not (math.isfinite(self.burst_constant_cap) and 0 < self.burst_constant_cap <= IMPULSE_FORCE_FACTOR):
            raise MjBalanceError(
                f"online burst_constant_cap must be in (0, {IMPULSE_FORCE_FACTOR}], got {self.burst_constant_cap!r}"
            )


_ONLINE_FIELDS = frozenset(f.name for f in fields(OnlineConfig))


class OnlineController(EstimatingController):
    """Estimator -> table lookup -> tau = -K (x_hat - x_d) for every case (a Python loop over the cases)."""

    def __init__(
        self,
        bm: BalanceModel,
        table: Any,
        config: OnlineConfig | None = None,
        estimator: EstimatorConfig | None = None,
    ) -> None:
        config = config or OnlineConfig()
        super().__init__(bm, estimator or EstimatorConfig(), seed=config.seed, compensate=False)
        from mjbalance.control.table import PushTable, cached_table

        self.table = table if isinstance(table, PushTable) else cached_table(bm.name, table)
        self.foot = self.table.check_model(bm)  # a table for another model or foot is refused here
        self.online = config
        self._none = self.table.lookup(bm, "impulse", 0.0, 1, site="head" if "head" in bm.site_names else None,
                                       height_m=None if "head" in bm.site_names else bm.com_height_m)  # fmt: skip
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._frontiers: dict[tuple[str, int], float] = {}
        self._rest_site = "head" if "head" in bm.site_names else bm.site_names[0]
        self.rest_posture = equilibrium_posture(bm, 0.0, self._rest_site, margin_rad=config.limit_margin_rad)
        self._rest_targets: dict[tuple, np.ndarray | None] = {}
        self.significant_sigma = SIGNIFICANT_SIGMA if bm.n_joints == 1 else SIGNIFICANT_SIGMA_LINKS
        self._predict_model = pinned_model(bm)
        self._prediction_guard = self.online.limit_guard if self.online.guard_in_prediction else None
        self._noise_costs: dict[tuple, float] = {}
        self._rest_loops: dict[tuple, tuple[RestLoop, np.ndarray]] = {}

    def reset_policy(self, n_cases: int) -> None:
        self._last_constant: list[tuple[np.ndarray, np.ndarray] | None] = [None] * n_cases
        self._held: list[tuple[float, int, str, float] | None] = [None] * n_cases
        self.beyond_table = [0] * n_cases
        self.choices: list[list[tuple[float, str, float, int, str]]] = [[] for _ in range(n_cases)]
        self._predicted: list[tuple[tuple, float, float, tuple[np.ndarray, np.ndarray], bool] | None] = [None] * n_cases
        self.predictions = [0] * n_cases
        self._impulse_choice: list[tuple | None] = [None] * n_cases
        self._unguarded: list[float | None] = [None] * n_cases
        self._burst_gains: list[tuple[float, np.ndarray] | None] = [None] * n_cases
        self.unguarded_choices = [0] * n_cases
        """Per case: how often an impulse's recovery was chosen without the guard (``UNGUARDED_IMPULSE``)."""
        self._onset: list[float | None] = [None] * n_cases
        """Per case: when the estimator last left ``none`` (s), None while it is there."""
        """Per case: (detected start, gains) of the last burst taken as an impulse; a candidate of its hold."""
        """Per case: the detected start (s) of the burst whose recovery runs without the guard (None: guarded)."""

    def _lookup(self, case: int, kind: str, size: float, direction: int, site: str) -> tuple[np.ndarray, np.ndarray]:
        """Entry for a push at ``site``; a site without entries uses the nearest site (by height) that has them,
        with the size scaled to the same moment about the ankle (F h / h_near), the quantity the lean depends on."""
        height = self.bm.site_height_m(site)
        key = (kind, round(size, 3), direction, round(height, 4))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        near = self._nearest_site(kind, site)
        if near is None:
            return self._none.gains, np.zeros(2 * self.bm.n_joints)
        size_near = size * height / self.bm.site_height_m(near)
        try:
            e = self.table.lookup(self.bm, kind, size_near, direction, site=near)
        except TableError:
            # beyond the largest entry (or no entries that way): the largest balanced entry of that site
            es = self.table.balanced_entries(self.foot, kind, near, direction)
            if not es:
                return self._none.gains, np.zeros(2 * self.bm.n_joints)
            self.beyond_table[case] += 1
            e = self.table.lookup(self.bm, kind, es[-1]["size"], direction, site=near)
        xd = e.desired_state
        if kind == "constant":  # rest inside the ranges under the push looked up (LIMIT_MARGIN_RAD)
            target = self.rest_target(e.gains, direction * size, site)
            xd = xd if target is None else target
        hit = (e.gains, xd)
        self._cache[key] = hit
        return hit

    def _update_held(self, case: int, est: PushEstimate) -> None:
        """Remember the impulse whose controller is held; a smaller one detected during the hold (the filter's
        rebound after a large impulse, measured on two_link at 12.5 N.s: 2 N.s right after) does not replace it."""
        det = self.estimators[case].detector
        if est.phase != "impulse" or det.last_impulse_time_s != est.time_s:
            return
        new = (est.size, est.direction, est.site, est.time_s)
        held = self._held[case]
        if held is not None and est.time_s - held[3] <= self.online.hold_s and held[0] >= new[0]:
            return
        self._held[case] = new

    def _active_hold(self, case: int, time_s: float) -> tuple[float, int, str, float] | None:
        held = self._held[case]
        return held if held is not None and time_s - held[3] <= self.online.hold_s else None

    def choose(self, case: int, est: PushEstimate) -> tuple[np.ndarray, np.ndarray]:
        """Gains and desired state for one case's estimate (module docstring)."""
        phase = est.phase
        if phase not in ("burst", "constant"):
            self._predicted[case] = None  # a later push is predicted afresh
        held = self._active_hold(case, est.time_s)
        if phase in ("impulse", "none") and held is not None:
            # also when the detector went back to none during the hold (a blip after the impulse: measured, four_link
            # 15.18 N.s, seed 0, a 4.4 N blip 0.05 s after the end put the zero-push entry on mid-recovery: a fall)
            return self._held_choice(case, est, held)
        if phase == "impulse":
            phase = "none"
        confident = est.force_std_n <= CONFIDENT_STD_FRACTION * abs(est.force_n) + CONFIDENT_STD_N
        last = self._last_constant[case]
        if not confident and last is not None:
            # a constant push changed (a jump raised the variance): hold the last choice while the estimate
            # re-learns, also while it passes through zero (a reversal) or looks like a new burst
            return last
        if phase == "none" or est.direction == 0 or est.size == 0:
            self._last_constant[case] = None
            return self._none.gains, np.zeros(2 * self.bm.n_joints)
        if phase == "constant":
            choice = self._lookup(case, "constant", est.size, est.direction, est.site)
            if self.online.predict_horizon_s > 0:
                choice = self._predicted_choice(case, est, choice, est.size, est.direction, None)
            self._last_constant[case] = choice
            return choice
        self._last_constant[case] = None
        # burst
        force = abs(est.force_n)
        direction = 1 if est.force_n > 0 else -1
        projected = max(est.size, force * C.IMPULSE_DURATION_S)
        if held is not None and projected < held[0]:
            return self._held_choice(case, est, held)  # a smaller burst during the hold
        if force < self.significant_sigma * est.force_std_n or not self._sites_agree(case, direction):
            return self._none.gains, np.zeros(2 * self.bm.n_joints)  # not yet told from noise: stay upright
        return self._burst_choice_for(case, est, force, direction, projected)

    def _burst_choice_for(
        self, case: int, est: PushEstimate, force: float, direction: int, projected: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """A burst's controller once it is told from noise (module docstring, ``burst``)."""
        start = self.estimators[case].detector.burst_start_s
        if est.time_s - start > BURST_NOT_IMPULSE_S:  # no impulse of the paper's kind: resisted as a constant push
            choice = self._lookup(case, "constant", force, direction, est.site)
            if self.online.predict_horizon_s > 0:
                choice = self._predicted_choice(case, est, choice, force, direction, None)
            return choice
        if self.online.burst_entries:
            chosen = self._burst_lookup(case, force, direction, est.site, projected)
            if chosen is not None:
                return chosen
        frontier = self._constant_frontier(est.site, direction)
        if self.online.burst_as == "constant" and force <= IMPULSE_FORCE_FACTOR * frontier:
            capped = min(force, self.online.burst_constant_cap * frontier)
            choice = self._lookup(case, "constant", capped, direction, est.site)
            if self.online.predict_horizon_s > 0:
                choice = self._predicted_choice(case, est, choice, force, direction, (capped, projected))
            return choice
        choice = self._lookup(case, "impulse", projected, direction, est.site)
        if self.online.predict_horizon_s > 0 and PREDICT_BURST_IMPULSE:
            return self._predicted_burst_impulse(case, est, choice, force, direction, projected)
        self._predicted[case] = None
        return choice

    def _predicted_burst_impulse(
        self,
        case: int,
        est: PushEstimate,
        choice: tuple[np.ndarray, np.ndarray],
        force_n: float,
        direction: int,
        projected_ns: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A burst taken as an impulse: the impulse entry (``choice``, the entry at the projected size, first; then up
        to ``PREDICT_CANDIDATES`` from ``BURST_IMPULSE_FLOOR`` x it up) whose predicted closed loop is best when the
        push goes on at the estimate until 0.1 s after the burst's detected start and then stops (module docstring,
        "Predicted choice"). Chosen again when the projected impulse moves by ``RESELECT_FRACTION`` or the last choice
        was predicted to fall, never sooner than ``RESELECT_MIN_S``."""
        key = ("burst-impulse", direction, est.site)
        last = self._last_prediction(case, key, projected_ns, est, every_max_s=False)
        if last is not None:
            return last
        n, site = self.bm.n_joints, est.site
        options = [choice]
        for g in self._candidate_gains("impulse", direction, site, BURST_IMPULSE_FLOOR * projected_ns):
            options.append((g, self._upright_target(g)))
        safe = True
        if len(options) > 1:
            ending, _ = self._impulse_ending(case, est, force_n, direction)
            rest = Hypothesis(ending, np.concatenate([self.rest_posture, np.zeros(n)]))
            best, safe = self._best_guarded_or_not(case, [Candidate(g, x) for g, x in options], [rest], est)
            choice = options[best]
            self.predictions[case] += 1
        self._predicted[case] = (key, projected_ns, est.time_s, choice, safe)
        self._burst_gains[case] = (self.estimators[case].detector.burst_start_s, choice[0])
        return choice

    def _last_prediction(
        self, case: int, key: tuple, size: float, est: PushEstimate, every_max_s: bool
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The last predicted choice under ``key`` if it still stands, else None (choose again): again when ``size``
        moved by ``RESELECT_FRACTION`` or the last choice was predicted to fall, with ``every_max_s`` also every
        ``RESELECT_MAX_S`` while the robot moves; never sooner than ``RESELECT_MIN_S``."""
        last = self._predicted[case]
        if last is None or last[0] != key:
            return None
        age = est.time_s - last[2]
        again = abs(size - last[1]) > RESELECT_FRACTION * last[1] or not last[4]
        if every_max_s:
            moving = float(np.max(np.abs(est.qd))) > RESELECT_MOVING_RAD_S
            again = again or (moving and age >= RESELECT_MAX_S)
        return last[3] if age < RESELECT_MIN_S or not again else None

    def _impulse_ending(self, case: int, est: PushEstimate, force_n: float, direction: int) -> tuple[Push, float]:
        """The rest of a burst as an impulse of the paper's kind: ``force_n`` until 0.1 s after the burst's start
        (``BURST_ONSET_LEAD_S`` before its detected start; at least one control period), and that remaining time
        (s)."""
        start = self.estimators[case].detector.burst_start_s
        onset = self._onset[case]
        if onset is not None and start - onset <= BLIP_MERGE_S:  # a blip just before: the push began with it
            start = onset
        start -= BURST_ONSET_LEAD_S
        remaining = max(start + C.IMPULSE_DURATION_S - est.time_s, C.CONTROL_PERIOD_S)
        return Push("impulse", force_n * remaining, direction, est.site, duration_s=remaining), remaining

    def _upright_target(self, gains: np.ndarray) -> np.ndarray:
        """The desired state ``policy`` gives upright gains: their rest target under no push (upright if none)."""
        target = self.rest_target(gains)
        return np.zeros(2 * self.bm.n_joints) if target is None else target

    def _predicted_choice(
        self,
        case: int,
        est: PushEstimate,
        choice: tuple[np.ndarray, np.ndarray],
        force_n: float,
        direction: int,
        burst: tuple[float, float] | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The candidate whose predicted closed loop is best (module docstring, "Predicted choice"); ``choice`` (the
        entry at the estimate) is the first candidate. ``burst``: (capped force, projected impulse) while the kind
        is not known, which adds the impulse hypothesis and candidates; None for a known constant push."""
        key = ("burst" if burst else "constant", direction, est.site)
        last = self._last_prediction(case, key, force_n, est, every_max_s=True)
        if last is not None:
            return last
        first = choice
        prev = self._predicted[case]
        keep = (
            prev[3]
            if KEEP_SAFE_IN_RECOVERY and burst is None and prev is not None and prev[0] == key and prev[4]
            else None
        )
        choice, safe, kept = self._predict_options(case, est, first, force_n, direction, burst, keep)
        lower = max(force_n - DOOMED_SIGMAS * est.force_std_n, DOOMED_FLOOR * force_n)
        if not kept and DOOMED_RETRY and lower < (1 - RESELECT_FRACTION) * force_n:
            # nothing holds the push at the estimate: choose for the smallest force the estimate allows
            retry, retry_safe, retry_kept = self._predict_options(case, est, first, lower, direction, burst)
            if retry_kept:
                choice, safe = retry, retry_safe
        self._predicted[case] = (key, force_n, est.time_s, choice, safe)  # not safe: predicted again soon
        return choice

    def _predict_options(
        self,
        case: int,
        est: PushEstimate,
        choice: tuple[np.ndarray, np.ndarray],
        force_n: float,
        direction: int,
        burst: tuple[float, float] | None,
        keep: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[tuple[np.ndarray, np.ndarray], bool, bool]:
        """One prediction of ``_predicted_choice`` for a push of ``force_n``: the best candidate, whether it keeps
        balance under every hypothesis, and whether any candidate keeps it under the push staying."""
        pb, site = self._predict_model, est.site
        n = pb.n_joints
        sizes = [force_n] if burst is None else sorted({burst[0], force_n})
        options = [choice]
        late = burst is None or not LATE_BURST_FRONTIER or force_n <= self._constant_frontier(site, direction)
        for f in sizes:
            late_gains = self._late_gains(direction, site, PREDICT_FLOOR * f, LATE_CEILING * f) if late else []
            for entry_gains in self._candidate_gains("constant", direction, site, PREDICT_FLOOR * f) + late_gains:
                target = self.rest_target(entry_gains, direction * f, site)
                if target is not None:
                    options.append((entry_gains, target))
        hypotheses = [Hypothesis(Push("constant", force_n, direction, site),
                                 self._rest_state(direction * force_n, site))]  # fmt: skip
        if burst is not None:  # the impulse entry as a candidate, and the push ending 0.1 s after its onset
            imp_gains, _ = self._lookup(case, "impulse", burst[1], direction, site)
            impulse_choice = (imp_gains, self._upright_target(imp_gains))
            options.append(impulse_choice)
            ending, remaining = self._impulse_ending(case, est, force_n, direction)
            upright_rest = np.concatenate([self.rest_posture, np.zeros(n)])
            hypotheses.append(Hypothesis(ending, upright_rest, remaining + IMPULSE_END_LAG_S,
                                         Candidate(*impulse_choice)))  # fmt: skip
        safe, kept = True, True
        if len(options) > 1:
            p = predict(pb, [Candidate(g, x) for g, x in options], hypotheses, est.q, est.qd,
                        self.online.predict_horizon_s, self._prediction_guard)  # fmt: skip
            extra = None
            near_rest = burst is None and self._near_rest(est, hypotheses[0].rest_state)
            if NOISE_COST and near_rest:
                # a known push, the robot near its rest: the encoder noise's share of each one's cost there
                extra = np.array([self._noise_cost(g, direction * force_n, site) for g, _ in options])
            incumbent = None
            if keep is not None and not near_rest:  # mid-recovery: a lower predicted cost alone does not switch
                incumbent = next((i for i, (g, _) in enumerate(options) if np.array_equal(g, keep[0])), None)
            best = best_candidate(p, np.arange(len(hypotheses)) == 0, extra, incumbent)
            choice, safe = options[best], bool(p.survived[best] == len(hypotheses))
            kept = bool(np.any(~p.failed[:, 0]))
            self.predictions[case] += 1
        return choice, safe, kept

    def _held_choice(self, case: int, est: PushEstimate, held: tuple[float, int, str, float]) -> tuple:
        """The controller of the held impulse: its entry, or with ``predict_horizon_s`` the predicted one. The same
        during the whole hold, also while a smaller burst (the filter's rebound) is seen."""
        choice = self._lookup(case, "impulse", held[0], held[1], held[2])
        if self.online.predict_horizon_s > 0:
            choice = self._predicted_impulse(case, est, held, choice)
        return choice

    def _predicted_impulse(
        self, case: int, est: PushEstimate, held: tuple[float, int, str, float], choice: tuple[np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """After a detected impulse: the impulse entry (of the whole chain, ``PREDICT_CANDIDATES`` spread over it,
        and ``choice``, the entry at the estimated size, first) whose predicted recovery from the estimated state,
        with no push, is best. The estimated size is rough (the integral runs until the end is seen), the state
        reached is what counts. Predicted once per impulse, and again while the choice is predicted to fall."""
        n = self.bm.n_joints
        upright_rest = np.concatenate([self.rest_posture, np.zeros(n)])
        settled = NOISE_COST and self._near_rest(est, upright_rest, HOLD_SETTLED_RAD)
        last = self._impulse_choice[case]
        if last is not None and last[0] == held and (last[4] or not settled):
            if last[3] or est.time_s - last[1] < RESELECT_MAX_S:
                return last[2]
        options = [choice] + [(g, np.zeros(2 * n)) for g in self._candidate_gains("impulse", held[1], held[2])]
        resisted = self._burst_gains[case]
        if (
            HOLD_KEEPS_BURST_GAINS
            and resisted is not None
            and resisted[0] == self.estimators[case].detector.burst_start_s
        ):
            options.insert(1, (resisted[1], np.zeros(2 * n)))  # the gains this burst was resisted with
        if settled:  # back near upright: the zero-push entry too, and the noise's share of each one's cost
            options.append((self._none.gains, np.zeros(2 * n)))
        safe = True
        if len(options) > 1:
            cands = []
            for g, _ in options:  # the desired state ``policy`` will use: the rest target of the gains, no push
                cands.append(Candidate(g, self._upright_target(g)))
            extra = None
            if settled:
                extra = np.array([self._noise_cost(g, 0.0, self._rest_site) for g, _ in options])
            best, safe = self._best_guarded_or_not(case, cands, [Hypothesis(None, upright_rest)], est, extra)
            choice = options[best]
            self.predictions[case] += 1
        self._impulse_choice[case] = (held, est.time_s, choice, safe, settled)
        return choice

    def _best_guarded_or_not(
        self, case: int, cands: list[Candidate], hypotheses: list[Hypothesis], est: PushEstimate, extra=None
    ) -> tuple[int, bool]:
        """The best candidate for an impulse's recovery (``best_candidate``) and whether it keeps balance under
        every hypothesis, with the joint-limit guard as the controller adds it; where no candidate keeps balance with
        the guard, also without it (``UNGUARDED_IMPULSE``), and if one does there, that one, the guard then off for
        this impulse (``_unguarded``)."""
        p = predict(self._predict_model, cands, hypotheses, est.q, est.qd, self.online.predict_horizon_s,
                    self._prediction_guard)  # fmt: skip
        best = best_candidate(p, extra_cost=extra)
        self._unguarded[case] = None
        if UNGUARDED_IMPULSE and self._prediction_guard is not None and not np.any(p.survived == len(hypotheses)):
            bare = predict(self._predict_model, cands, hypotheses, est.q, est.qd, self.online.predict_horizon_s)
            if np.any(bare.survived == len(hypotheses)):
                self._unguarded[case] = self.estimators[case].detector.burst_start_s
                self.unguarded_choices[case] += 1
                best = best_candidate(bare, extra_cost=extra)
                return best, True
        return best, bool(p.survived[best] == len(hypotheses))

    def _nearest_site(self, kind: str, site: str) -> str | None:
        """The site with ``kind`` entries (for this foot) nearest in height to ``site``; None if there is none."""
        sites = self.table.sites(self.foot, kind)
        height = self.bm.site_height_m(site)
        return min(sites, key=lambda s: abs(self.bm.site_height_m(s) - height)) if sites else None

    def _candidate_gains(self, kind: str, direction: int, site: str, floor: float = 0.0) -> list[np.ndarray]:
        """Gains of up to ``PREDICT_CANDIDATES`` balanced ``kind`` entries of size ``floor`` and up (a size at
        ``site``; at the nearest site with entries, scaled to the same ankle moment), spread evenly in size."""
        near = self._nearest_site(kind, site)
        if near is None:
            return []
        return self._spread_gains(self.table.balanced_entries(self.foot, kind, near, direction), site, near, floor)

    def _late_gains(self, direction: int, site: str, floor: float, ceiling: float = math.inf) -> list[np.ndarray]:
        """Gains of up to ``PREDICT_CANDIDATES`` balanced late entries (``mjbalance.synthesis.late``) of force
        ``floor`` to
        ``ceiling``, from the nearest site that has them (the forces scaled to the same ankle moment), spread evenly in
        force; none without ``OnlineConfig.late_entries`` or where the table has none that way."""
        if not self.online.late_entries:
            return []
        height = self.bm.site_height_m(site)
        found = [(abs(self.bm.site_height_m(s) - height), s, es) for s in self.bm.site_names
                 if (es := self.table.late_entries(self.foot, s, direction))]  # fmt: skip
        if not found:
            return []
        _, near, es = min(found, key=lambda f: f[0])
        ceiling_near = ceiling * height / self.bm.site_height_m(near)
        return self._spread_gains([e for e in es if e["size"] <= ceiling_near], site, near, floor)

    def _spread_gains(self, entries: list[dict], site: str, near: str, floor: float) -> list[np.ndarray]:
        floor_near = floor * self.bm.site_height_m(site) / self.bm.site_height_m(near)
        es = [e for e in entries if e["size"] >= floor_near]
        if len(es) > PREDICT_CANDIDATES:  # evenly spread in size, not by order: a chain is denser near its frontier
            sizes = np.array([e["size"] for e in es])
            targets = np.linspace(sizes[0], sizes[-1], PREDICT_CANDIDATES)
            es = [es[i] for i in np.unique(np.abs(sizes[None] - targets[:, None]).argmin(axis=1))]
        return [np.asarray(e["gains"], float) for e in es]

    def _near_rest(self, est: PushEstimate, rest_state: np.ndarray, within_rad: float = NEAR_REST_RAD) -> bool:
        """Whether the estimated state is within ``within_rad`` of ``rest_state``'s angles and every estimated joint
        speed below ``NEAR_REST_RAD_S`` (where the noise's share of the cost is what tells gains apart)."""
        n = self.bm.n_joints
        close = np.max(np.abs(est.q - rest_state[:n])) <= within_rad
        return bool(close and np.max(np.abs(est.qd)) <= NEAR_REST_RAD_S)

    def _noise_cost(self, gains: np.ndarray, force_n: float, site: str) -> float:
        """The encoder noise's expected share of the predicted cost (``predict_horizon_s`` x ``jitter.cost_rate``)
        for ``gains`` at rest under ``force_n`` at ``site`` (the force rounded to ``REST_FORCE_STEP_N``)."""
        force = round(force_n / REST_FORCE_STEP_N) * REST_FORCE_STEP_N
        key = (gains.tobytes(), force, site)
        if key not in self._noise_costs:
            loop_key = (force, site)
            if loop_key not in self._rest_loops:
                self._rest_loops[loop_key] = self._rest_loop(force, site)
            loop, kalman = self._rest_loops[loop_key]
            self._noise_costs[key] = self.online.predict_horizon_s * cost_rate(loop, gains, kalman)
        return self._noise_costs[key]

    def _rest_loop(self, force_n: float, site: str) -> tuple[RestLoop, np.ndarray]:
        """``jitter.rest_loop`` at the rest posture under ``force_n`` at ``site``, with the filter's steady-state
        gain."""
        loop = rest_loop(self.bm, self._rest_state(force_n, site), force_n, site, self.config)
        return loop, loop.kalman_gain()

    def _rest_state(self, force_n: float, site: str) -> np.ndarray:
        """The state (2n,) the closed loop should rest at under ``force_n`` at ``site``: the least-effort posture
        ``limit_margin_rad`` inside the ranges (upright's rest posture where there is none)."""
        q = cached_equilibrium_posture(self.bm.name, float(force_n), site, self.online.limit_margin_rad)
        q = self.rest_posture if q is None else q
        return np.concatenate([q, np.zeros(self.bm.n_joints)])

    def _sites_agree(self, case: int, direction: int) -> bool:
        """Whether no filter of the bank that is at all likely (``AGREE_MIN_PROBABILITY``) sees a significant push
        the other way: in a burst's first periods the head's and the hip's filters of two_link can both be
        confident of opposite signs, and the likelier one is the wrong one for some periods (module docstring)."""
        bank = self.estimators[case]
        if len(bank.filters) < 2:
            return True
        prob = bank.site_probabilities()
        for f, p in zip(bank.filters, prob, strict=True):
            if p >= AGREE_MIN_PROBABILITY and -direction * f.force_n > self.significant_sigma * f.force_std_n:
                return False
        return True

    def _burst_lookup(
        self, case: int, force: float, direction: int, site: str, projected_ns: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The burst entry at or above ``force`` at the nearest site with burst entries (the force scaled to the same
        ankle moment), with its desired state (``burst.burst_desired_state``); above the largest entry the projected
        impulse's entry; None where the table has no burst entries that way."""
        sites = self.table.burst_sites(self.foot)
        if not sites:
            return None
        height = self.bm.site_height_m(site)
        near = min(sites, key=lambda s: abs(self.bm.site_height_m(s) - height))
        es = self.table.burst_entries(self.foot, near, direction)
        if not es:
            return None
        f_near = force * height / self.bm.site_height_m(near)
        e = next((e for e in es if e["size"] >= f_near - 1e-9), None)
        if e is None:  # beyond every burst entry: a force that no constant entry would hold through the burst
            return self._lookup(case, "impulse", projected_ns, direction, site)
        key = ("burst", near, direction, e["size"])
        hit = self._cache.get(key)
        if hit is None:
            gains = np.asarray(e["gains"], float)
            xd = burst_desired_state(self.bm, gains, float(e["lean_fraction"]), direction * e["size"], near,
                                     self.online.limit_margin_rad)  # fmt: skip
            hit = self._cache[key] = (gains, xd)
        return hit

    def _constant_frontier(self, site: str, direction: int) -> float:
        """The largest balanced constant entry at the site with entries nearest to ``site`` (0 if none)."""
        key = (site, direction)
        if key not in self._frontiers:
            near = self._nearest_site("constant", site)
            es = self.table.balanced_entries(self.foot, "constant", near, direction) if near else []
            self._frontiers[key] = es[-1]["size"] if es else 0.0
        return self._frontiers[key]

    def _guard_off(self, case: int, est: PushEstimate) -> bool:
        """Whether this step runs without the guard: the burst the unguarded choice was made for is the latest one,
        and it is still on or its impulse still held (``UNGUARDED_IMPULSE``)."""
        start = self._unguarded[case]
        if start is None:
            return False
        det = self.estimators[case].detector
        if det.burst_start_s != start:
            self._unguarded[case] = None  # a new burst began
            return False
        if est.phase == "burst" or self._active_hold(case, est.time_s) is not None:
            return True
        self._unguarded[case] = None
        return False

    def rest_target(self, gains: np.ndarray, force_n: float = 0.0, site: str | None = None) -> np.ndarray | None:
        """``equilibrium.rest_desired_state`` at ``limit_margin_rad`` under ``force_n`` at ``site`` (default: no
        push), the force rounded to ``REST_FORCE_STEP_N`` and the result cached per gain set; None when no such
        posture exists (the caller keeps the table's x_d)."""
        site = site or self._rest_site
        force = round(force_n / REST_FORCE_STEP_N) * REST_FORCE_STEP_N
        key = (gains.tobytes(), force, site)
        if key not in self._rest_targets:
            self._rest_targets[key] = rest_desired_state(self.bm, gains, force, site, self.online.limit_margin_rad)
        return self._rest_targets[key]

    def policy(self, case: int, est: PushEstimate) -> np.ndarray:
        self._update_held(case, est)
        if est.phase == "none":
            self._onset[case] = None
        elif self._onset[case] is None:
            self._onset[case] = est.time_s
        gains, xd = self.choose(case, est)
        if not np.any(xd):  # upright: rest inside the ranges (LIMIT_MARGIN_RAD), under a small push if one is seen
            band = self.estimators[case].detector.band_n(est.force_std_n)
            small = self.significant_sigma * est.force_std_n <= abs(est.force_n) <= band
            target = self.rest_target(gains, est.force_n if small else 0.0, est.site)
            xd = xd if target is None else target
        tau = -gains @ (np.concatenate([est.q, est.qd]) - xd)
        if self.online.limit_guard is not None and not self._guard_off(case, est):
            tau = tau + self.online.limit_guard.torques(est.q, est.qd, self.bm.joint_range_rad)
        return tau


@register("online")
def online_controller(
    bm: BalanceModel,
    push: Any = None,
    table: str | Path | Any | None = None,
    noise_deg: float | None = None,
    estimator: EstimatorConfig | None = None,
    **options: Any,
) -> OnlineController:
    """The online controller (the ``push`` argument is ignored: the controller must estimate it). ``options`` that
    name an ``OnlineConfig`` field set it (``seed``, ``limit_guard``, ...); the others are other controllers'."""
    est = estimator or EstimatorConfig()
    if noise_deg is not None:
        est = EstimatorConfig(**{**est.__dict__, "noise_deg": float(noise_deg)})
    config = OnlineConfig(**{k: v for k, v in options.items() if k in _ONLINE_FIELDS})
    return OnlineController(bm, table, config, est)
