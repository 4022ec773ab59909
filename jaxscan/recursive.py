"""Variant "recursive": the robust observer's least squares from per-face statistics.

The default observer of `jaxscan simulate`, replay and `simulate.default_scenario` (since
December 2026; the windowed "robust" stays selectable as the reference). Status (measured on
the 2-core machine, float64, batch 1): `simulate(default_scenario(variant="recursive"),
save="summary")` runs at about 0.025 s per simulated second (blocks of 8 rays;
`benchmarks/bench_simulate.py --variants` and results/variants.md for every variant and
batch size). The default scene (noise, surface walk, from 20 deg / +30 %, 5 s): over seeds
0-31, final orientation median 0.24 (seeds 0-15) and 0.28 deg (16-31), at most 0.83 deg,
size within 0.21 %; after 2 s, 25 of the 32 seeds stay below 1 deg, the other 7 have
excursions of 1.2-37 deg from which they recover by 5 s (issue 17's goal: none above 1 deg;
the robust variant on seeds 0-7: finals 0.43-1.26 deg, median 1.01 against 0.28 here, sizes
within 0.93 %, every seed above 1 deg after 2 s, at most 1.3-5.1). Without noise, with a
fast pan, from 20 deg about 16 random axes and +-30 % size: within 2.9 deg after 0.6 s
(tests/test_recursive.py checks four). Defaults measured on those cases (the harness: the
default scene's seeds and random axes, `solve_every` 1, 4, 8, 16, with and without the trust
region): the trust region took the default scene from 7 of 16 seeds with excursions (up to
59 deg) to 2-4 and the fast-pan runs that never recovered from 5 of 8 to none; blocks of 16
(0.020 s) were better on the noisy scene but left 3 of 16 fast-pan runs at 19-39 deg. Twist
paths off (with omega = v = 0.02 the noisy plane rates made it wander by up to 38 deg even
without the walk), the walk weighting (`walk_step`), a wider misfit gate (0.05 rad / 5 mm)
averaged over 0.1 s and a 5-s time constant. Moving targets: with the twist paths off it
lags a cube rotating at 10 deg/s by 8.8-10.4 deg and one translating at 5 mm/s by 5.3-5.5 mm
(issue 9's comparison cases: 3 faces, noise, from 20 deg / 2 cm / +30 %, 3 s, 4 noise keys);
with them on at `TWIST_GAIN`, 0.52-0.84 deg and 0.63-0.99 mm (1 face: 0.7-1.7 deg
rotating, 2.2-4.4 deg and 6.5-10 mm translating; see `TWIST_GAIN`). They stay off by
default: on the default scene (walk on) they cost accuracy (final median 1.10 deg at
TWIST_GAIN against 0.27 off, every seed above 1 deg after 2 s). Without noise (fast pan),
with the twist paths on, it tracks a cube rotating at 10 deg/s or translating at 5 mm/s
(tests).

The robust variant (`jaxscan.robust`) re-fits a window of recent rays at every update, so an
update costs O(window). Everything its least squares reads from the window is a weighted sum
over points: per face, the weight, the sum of the body-frame points and their scatter for the
plane fit, and the same three sums times the points' age tau and tau^2 for the plane-rate fit
of the twist paths; per silhouette row, J^T W J and J^T W r. This variant keeps those sums in
the observer's carry (`RecursiveState`, `ObserverState.variant_state`) and adds each new ray
once, so an update costs O(new rays):

- **Blocks of new rays.** An update takes the next `solve_every` update rays (the run
  engine passes them as `UpdateInputs` with a leading block axis, `observer.update_block`;
  no window, `window_size` 0), L the step of the block's last active ray. Each ray is put
  into {B} of the estimate at its own step (X[L] propagated back with its motion; the
  estimate is corrected once a block, so this is the estimate of its arrival),
  bias-compensated at its predicted incidence when `ObserverConfig.bias_model` is set
  (`observer.compensate_bias`), and assigned to the face (`faces.mesh_faces`) the
  estimate's ray cast hits (12 triangles); a miss adds nothing. The block's rays enter
  the sums together, each at its age and with that age's forgetting, then one least
  squares and one correction, each gain g as the block's n per-ray updates would apply it
  to a correction that stays put, 1 - (1 - g)^n (`block_gains`). Why blocks: XLA:CPU runs
  a scan step as ~180 small kernels whatever their size, so the per-ray variant
  (`solve_every` = 1) cost ~60 us an update ray, 0.06-0.09 s per simulated second of the
  default scene; in blocks of 16 the same kernels handle 16 rays: 0.020 s (measured in
  one process, quiet machine; 8: 0.025, 32: 0.014).
- **Gated once, on arrival.** Instead of the robust fit's Cauchy reweighting of the window, a
  point farther than `gate_distance` from its face's currently fitted plane is left out,
  once that face holds `min_face_points` of weight.
- **Forgetting.** Every sum decays as exp(-age / `time_constant`) (infinite: plain sums).
  Ages are kept relative to the latest update: when the time moves on by dt, the moments of
  tau, tau^2 shift binomially (`face_sums.shift_moments`) before the decay.
- **Settling.** A face is assigned once, by the estimate of the ray's arrival; the robust
  variant re-assigns its whole window every update. Points assigned while the estimate was
  far off would stay for `time_constant`, so the sums also forget at (1 - fit) /
  `settle_time` (`window_fit.fit_gate` of the update's full correction). Measured without
  noise, fast pan, 1 s from 20 deg / +30 %, gains R = s = 0.02: no extra forgetting 47 deg
  (7.1 deg without silhouettes); settle_time 0.02 / 0.05 / 0.2 s: 0.029 / 0.023 / 45 deg
  (0.002 / 0.014 / 0.32 deg without silhouettes). Default 0.05 s.
- **Corrections move the statistics, not the points.** A correction T <- T C, C = (Rc, tc)
  (rotation Rc = exp(R theta), translation tc = p dp, in {B}) moves every stored body-frame
  point by the same rigid map q -> Rc^T (q - tc), so the sums transform in closed form
  (`face_sums.rigid_transform`: sum -> Rc^T (sum - N tc), scatter -> Rc^T (S - sum tc^T - tc sum^T +
  N tc tc^T) Rc), exactly. A silhouette pair moves as b -> b - H delta (first order: its
  Jacobians are the ones of each row's arrival).
- **The estimate's own motion.** A point is put into {B} at its own step, with the estimate
  then current. Between updates the estimate moves with its twist, so a stored body-frame
  point stays where it is if the target moves as estimated: propagation needs no transform.
  The robust variant instead re-maps each window point with the *current* twist; a twist
  correction (omega_e, v_e) applied now moves a point of age tau (< 0) by
  -tau (omega_e x q + v_e) (first order), which is what the plane rates measure. The sums
  follow in closed form to first order (`face_sums.twist_transform`): each age-k moment
  takes the next one's share, so the sums keep age^3 moments too
  (`face_sums.FACE_AGE_POWERS`), only so that the age^2 ones the rate fit reads follow (the
  age^3 ones, which would need age^4 ones, stay). Without the twist paths
  (`RecursiveOptions.twist_paths`, off where omega = v = 0) only the age^0 sums are kept.
  Measured with the twist paths on (issue 9's cases, 0.002, 4 noise keys): keeping only up
  to age^2, as at first, left the age^2 sums off after each twist correction, and 3 faces
  translating ended 32 deg off on one key, 3 faces stationary 7.5 deg (0.94 and 0.64 deg
  with the age^3 sums). Without this transform the plane rates would report a twist error
  already corrected until it is forgotten, and the twist paths would overshoot. A wrench
  correction's effect on past points (order tau^2) is neglected likewise.
- **The same least squares as robust** (`jaxscan.window_fit`), from the sums: plane normals
  and offsets (`face_sums.face_planes`, `window_fit.pose_rows`), silhouettes, damping
  (`window_fit.solve_pose`), plane rates (`face_sums.face_rates`,
  `window_fit.plane_rate_rows`, `window_fit.solve_twist`), the twist gate, gains and size
  floor (`window_fit.correct`), with the same gains R, omega, alpha, p, v, a, s.
  One difference: each face's plane rates are weighted by their information with the
  plane's tilt and offset marginalised out (`window_fit.FaceRates.information`), where
  robust weighs each face by its weight, time variance and spread as if those were
  uncorrelated. Within
  one pan sweep a point's age goes with its place on the face, so a tilt reads as an offset
  rate and the uncorrelated weights overstate the rates (tests: about 60 times for a face
  seen in one sweep). Measured (default scene, twist paths at 0.002, 8 keys): from the exact
  estimate without the walk the largest error after 2 s fell from 46.8 to 4.3 deg; with the
  walk from 20 deg, final median 1.25 -> 1.05 deg; issue 9's moving cases unchanged.
- **Range rows whitened along the scan lines** (`RecursiveOptions.whitened_range_rows`, off
  by default: it helps where the data have the walk and costs where they do not, below;
  `jaxscan.line_rows`). The surface walk makes the rays of one scan line one correlated
  measurement, across the cube's edges too, and the plane fits above weigh each ray alone (1
  / (sigma^2 + k a^2), `walk_step`); `benchmarks/bench_bound.py` measured that weighting at
  0.289 deg / 0.293 % rms on the default scene (5 s, oracle at the truth) against 0.180 /
  0.181 with each line's covariance. So, once the estimate has settled, the pose and size
  rows are each ray's range residual, linear in the correction through a 13-vector that
  every face shares, whitened by a Kalman filter of the walk level along its line; their 13
  x 13 sum moves exactly with each correction, like the face sums. Each ray enters it with
  weight `settled` (the walk weighting's factor below), and the plane rows above stand in
  with weight 1 - settled (while the estimate is far off: rays then are assigned to the
  wrong faces near the edges and linearised far from the truth); a ray whose innovation
  exceeds `row_gate` sigmas is left out. The plane fits still gate each point, weigh the
  faces in the damping and feed the twist paths. Measured (off -> on): the default scene
  (walk, 5 s, from 20 deg / +30 %, seeds 0-31) final orientation median 0.246 -> 0.304 deg,
  above 0.3 deg 12 -> 16 of 32, runs with an error above 1 deg after 2 s 6 -> 0 (largest
  1.86 -> 0.83 deg), |size| at most 0.225 -> 0.223 %. The rows' solve alone is better than
  the running observer: started at the truth with the gains at 1e-9, the full correction at
  4.85 s was 0.08-0.28 deg on seeds 0-7 (the oracle linear estimator on the same noise,
  position free: 0.07-0.33), where the observer with its default gains, started at the truth
  too, ends at 0.07-0.40 deg (why is open). Medians of 4 keys, GOALS.md's rows (noise, no
  walk): 2 faces size 0.611 -> 0.494 % (goal 0.5), pose 0.212 -> 0.288 deg, 0.363 -> 0.406
  mm; 3 faces pose 0.077 -> 0.168 deg, 0.148 -> 0.189 mm, size 0.030 -> 0.041 %; orientation
  alone 0.145 -> 0.158 deg; size alone 0.034 -> 0.076 %; one face size 0.381 -> 0.113 %,
  position 0.83 -> 0.82 mm; rotating without noise 0.221 -> 0.241 deg; settling 1.55 -> 1.27
  s. `benchmarks/bench_replay.py`'s 20 still bags (written without the walk): orientation
  median 0.399 -> 0.310 deg, position 0.309 -> 0.500 mm, |size| 0.159 -> 0.226 %;
  orientation within 1 deg 20 -> 18 of 20 (one-face views: case09 0.40 -> 1.34 deg, case16
  0.65 -> 1.12), size within 1 % 17 of 20 both (case09 -1.29 %, case10 -1.15, case16 -1.85
  on; case19 -1.62 -> -0.23): where the data have no walk, whitening for one discards the
  absolute level of each line, which a one-face view needs for its tilt across the lines.
  Hence off by default. Each row is built at the estimate's predicted point moved by the
  filter's prediction of the walk, not at the measured point (`line_rows.add_rows`): with
  the measured point every row's rotation derivative carries its own noise, which whitening
  turns into a bias (oracle at the truth: 0.57 against 0.21 deg rms).
- **Silhouettes.** Each update adds the silhouette mid-rays before each of its rays, the
  ones after each but its last active ray (known by the next one's step), and the one after
  the previous block's last ray (carried as pending), in {B} at their rays' steps
  (`UpdateInputs.edges`, `observer.edge_rays`): Jacobian by `window_fit.silhouette_chords`,
  weight gated by a Cauchy weight of 3 edge sigmas on arrival. By default a row measures
  the mid-ray's signed distance from the estimate's outline (`faces.silhouette_distance`,
  differentiated through the outline feature nearest the ray only), where robust measures
  its chord through the estimate (`RecursiveOptions.silhouette_distance`, measured there).
  The numbers above this list were measured with the chord rows (4 mm); on the default
  scene the distance rows measured about the same (64 seeds), on recorded one-face views
  much better.
- **Across the scan lines** (`RecursiveOptions.across_line_silhouettes`, on by default).
  The in-line mid-rays find the outline only where a scan line crosses it; an outline
  parallel to the lines (a head-on cube's top and bottom edges under a horizontal scan
  plane) is crossed only *between* lines. So each update ray ii also pairs with ii -
  n_scans, the previous revolution at the same mirror step (known, in the past): where that
  ray is in view, returned and is off the target, the mid-ray of the two is a silhouette
  row, in {B} at the two rays' mean step. The rays of one line next to one outline edge
  share a single crossing (the line's offset from the edge), so their errors are one error:
  the k-th across-line edge of a run of consecutive ones weighs 1 / (k (k + 1)), a run's
  weights summing to less than 1 whatever its length, from the steps so far. Measured on
  GOALS.md's one-face position row without noise: the vertical error 11.5 -> 0.3 mm by 0.4
  s (docs/recursive-silhouettes.md: the other rows and the replay bags).
- **Silhouette sigmas from the gap** (`RecursiveOptions.edge_sigma_from_gap`, on, and
  `edge_gap_floor`, 0.1 mm). A mid-ray's place on the outline is uniform over the gap
  between its pair's rays *across* the outline: each pair's two rays are put into {B} at
  their own steps and the difference of their distances from the outline feature nearest
  the mid-ray is that gap (`window_fit.silhouette_chords`); sigma = gap / sqrt(12), in
  quadrature with the floor. With a still target the beam grid is fixed: an edge across the
  scan lines falls between the same two mirror steps revolution after revolution, so those
  in-line rows repeat one error (up to half a beam spacing), and count as one row per run
  of revolutions (`observer.edge_rays`'s run_scale, 1 / (k (k + 1))); the across-line pair
  there differs across the edge by the pan's drift only, and pins it. Measured (noise-free
  2-face row from the exact estimate, 8 sideways placements within a beam spacing:
  benchmarks/results/silhouette_grid.md; GOALS.md's rows, the default scene and the replay
  bags: docs/recursive-silhouettes.md): the 2-face size's placement error about a quarter
  of what it was; the cost, without noise (the planes exact), more weight on the grid's
  error: the rotating row 0.221 -> 0.290 deg, the exact start's drift 0.016 -> 0.143 deg.
"""

from __future__ import annotations

import dataclasses
import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxscan import _options, line_rows, window_fit
from jaxscan import observer as obs
from jaxscan.face_sums import (
    FACE_AGE_POWERS,
    EdgeMoments,
    FaceMoments,
    decay,
    face_planes,
    face_rates,
    matvec,
    rigid_transform,
    shift_moments,
    twist_transform,
)
from jaxscan.faces import Faces, mesh_faces
from jaxscan.lie import so3_exp
from jaxscan.raycast import raycast
from jaxscan.spd import solve_spd

USES_EDGES = True
"""`observer.uses_edges`: the simulation passes each update's silhouette mid-rays."""


class RecursiveOptions(window_fit.FitOptions):
    """Options of variant "recursive" (see the module docstring): those of
    `window_fit.FitOptions` (robust's options) with the same meaning (weights are
    forgetting-weighted point counts; `outlier_scale` is not used: points are gated on
    arrival instead), and:

    Arguments:
        time_constant: s, in (0, inf]; the statistics forget as exp(-age / time_constant)
            (inf: plain sums, nothing forgotten) once the estimate fits them. A number (one
            compiled program per value, as every other option) or a scalar array (traced:
            what `jaxscan tune` tunes and differentiates; not range-checked here).
        settle_time: s, in (0, inf]; while it does not (the misfit gate `window_fit.fit_gate`
            of the full corrections averaged over `mismatch_time`, below 1), they also forget
            at rate (1 - gate) / settle_time: points assigned to faces by an estimate far off
            are dropped quickly.
        mismatch_time: s, in [0, inf); the full corrections are averaged over it before the
            misfit gate reads them (0: each update's own). Noise averages out of the
            average, a persistent misfit does not.
        silhouette_distance, edge_sigma: on, and 1.3 mm (robust: off, 4 mm): a silhouette
            mid-ray's row is its signed distance from the estimate's outline
            (`faces.silhouette_distance`), not its chord; `edge_sigma` is its sigma where
            `edge_sigma_from_gap` is off (measured: docs/recursive-silhouettes.md).
        twist_gate_angle, twist_gate_length: rad, m: the misfit gate's scales (robust's
            meaning; they gate the twist paths too). Wider than robust's 0.02 rad / 2 mm:
            under the default noise and walk the corrections fluctuate at about that size,
            and a narrower gate keeps forgetting good points (module docstring).
        walk_step: m, in [0, inf): the surface walk's step (eq. 5.4; the default noise
            model's 0.9 mm). Once the estimate has settled (`settled_angle`,
            `settled_length`), a ray k consecutive steps into the target carries k walk
            steps and is weighted 1 / (1 + k walk_step^2 / range_sigma^2). 0: equal weights.
        settled_angle, settled_length: rad, m, > 0: the misfit scales of "settled" for
            the walk weighting (robust's narrow gate): while the estimate is far off, the
            rays nearest the silhouette, which the weighting favours, are the likeliest to
            be assigned to the wrong face.
        gate_distance: m, in (0, inf]; a new point farther than this from its face's fitted
            plane is left out (once the face holds `min_face_points` of weight).
        silhouette_rates: let the silhouette rows' rate (their residuals' trend with age)
            inform the velocity error, as in robust. Off by default: measured, without
            noise, from the exact estimate with a fast pan, the velocity then drifts (2.6 mm
            position error after 0.6 s against 0.07 mm without; the mid-rays' half-step
            bias changes along the sweep and reads as a rate).
        solve_every: int >= 1; update rays taken together: the run engine passes blocks of
            this many consecutive update rays (`observer.update_block`); each block's rays
            enter the statistics at once (vectorised), then one solve and correction, each
            gain g applied as its per-ray equivalent over the block's n rays,
            1 - (1 - g)^n (`block_gains`). 1: a solve per ray.
        trust_angle, trust_length: rad, m, in (0, inf]: the full correction's rotation
            |theta| and its (dp, ds) are scaled down to at most these before the gains
            (inf: not at all). The first solves, from a few points assigned by an estimate
            20 deg off, asked for corrections of ~90 deg: measured, the estimate went from
            20 to 40 deg within 0.05 s and some runs never recovered (module docstring).
        twist_paths: whether the program computes the twist paths' plane-rate fit (and keeps
            the age moments and the twist transform of the sums it needs). True: always;
            False: never (omega and v must then be 0: a traced nonzero value has no
            effect); None (default): decided where a run starts (`resolve_config`), from the
            gains: off where omega and v are 0 (the default gains), on where they are not
            or are traced (under `jax.grad`, e.g. the tuner). Off is the same run as on with
            omega = v = 0 (to float rounding) in a smaller program: measured (default
            scene, 1 s, float64, 2-core machine, one process each), first call 15.6 ->
            12.2 s at batch 1, 21.5 -> 16.3 s at 64; steady 0.026 -> 0.024 s per simulated
            second at batch 1, 4.0e6 -> 4.7e6 scenario-steps/s at 64, 4.3e6 -> 5.0e6 at 1024.
        whitened_range_rows: the pose and size rows from each ray's range residual,
            whitened along its scan line for a surface walk of `walk_step` (`jaxscan.line_rows`;
            module docstring), once the estimate has settled. Off by default (the face sums'
            plane fits alone): measured, it helps on the default scene (walk on) and costs
            on data without the walk, e.g. the recorded one-face views (module docstring).
        row_gate: sigmas, > 0: a ray whose innovation along its line exceeds this many of
            its sigmas is left out of the whitened rows (inf: none).
        edge_sigma_from_gap, edge_gap_floor: on, 0.1 mm (m, in [0, inf)): with the distance
            rows, a row's sigma is its pair's gap across the outline over sqrt(12) (in
            quadrature with the floor), in-line runs across revolutions count once (module
            docstring). Off: `edge_sigma`, every revolution's in-line rows at full weight.
        across_line_silhouettes: also a silhouette row between each update ray and the
            previous revolution's ray at the same mirror step (`observer.edge_rays`'s
            across-line edge, `observer.edge_line_step`), its sigma scaled by the gap
            between the lines and by sqrt(k (k + 1)) along a run (module docstring). On by
            default: measured on GOALS.md's rows (the default options otherwise; medians of
            4 noise keys, off -> on): one face, late position 5.24 -> 0.83 mm (the goal: 3
            mm) and size 0.384 -> 0.381 %; 2 faces, pose 0.184 -> 0.212 deg, 0.369 -> 0.363
            mm, size 0.636 -> 0.611 %; 3 faces, pose 0.118 -> 0.077 deg, 0.079 -> 0.148 mm,
            orientation alone 0.124 -> 0.145 deg, size alone 0.024 -> 0.034 %; rotating
            without noise, second-half mean 0.142 -> 0.221 deg (goal 1 deg); the default
            scene (walk, 8 seeds) final median 0.255 -> 0.250 deg, the largest error after
            2 s 1.40 -> 1.19 deg; about 5 % more time per simulated second (0.0261 ->
            0.0275 s, one process, interleaved).
    """

    # Not static: the tuner passes it as a traced array (a Python number stays a static
    # leaf under `equinox.filter_jit`, one program per value, like the static options).
    time_constant: float | Float[Array, ""] = 5.0
    settle_time: float = eqx.field(default=0.05, static=True)
    mismatch_time: float = eqx.field(default=0.1, static=True)
    walk_step: float = eqx.field(default=0.0009, static=True)
    edge_sigma: float = eqx.field(default=0.0013, static=True)
    silhouette_distance: bool = eqx.field(default=True, static=True)
    twist_gate_angle: float = eqx.field(default=0.05, static=True)
    twist_gate_length: float = eqx.field(default=0.005, static=True)
    settled_angle: float = eqx.field(default=0.02, static=True)
    settled_length: float = eqx.field(default=0.002, static=True)
    gate_distance: float = eqx.field(default=0.01, static=True)
    silhouette_rates: bool = eqx.field(default=False, static=True)
    solve_every: int = eqx.field(default=8, static=True)
    trust_angle: float = eqx.field(default=0.2, static=True)
    trust_length: float = eqx.field(default=0.02, static=True)
    twist_paths: bool | None = eqx.field(default=None, static=True)
    across_line_silhouettes: bool = eqx.field(default=True, static=True)
    whitened_range_rows: bool = eqx.field(default=False, static=True)
    row_gate: float = eqx.field(default=4.0, static=True)
    edge_sigma_from_gap: bool = eqx.field(default=True, static=True)
    edge_gap_floor: float = eqx.field(default=0.0001, static=True)

    def __check_init__(self):
        if not (self.twist_paths is None or isinstance(self.twist_paths, bool)):
            raise ValueError(
                f"RecursiveOptions.twist_paths = {self.twist_paths!r}: must be true, false or "
                "None (decided from the gains)"
            )
        if self.twist_paths is False and self.silhouette_rates:
            raise ValueError(
                "RecursiveOptions.silhouette_rates = True needs the twist paths: "
                "twist_paths = False leaves them out"
            )
        for name, unit in (
            ("time_constant", "s"),
            ("settle_time", "s"),
            ("gate_distance", "m"),
            ("row_gate", "sigmas"),
        ):
            value = getattr(self, name)
            if isinstance(value, jax.Array | jax.core.Tracer):
                continue  # a traced time constant (the tuner's): checked where it is made
            if not (isinstance(value, numbers.Real) and value > 0):
                raise ValueError(f"RecursiveOptions.{name} = {value!r}: must be in (0, inf] {unit}")
        for name, unit in (
            ("settled_angle", "rad"),
            ("settled_length", "m"),
            ("trust_angle", "rad"),
            ("trust_length", "m"),
        ):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"RecursiveOptions.{name} = {value!r}: must be in (0, inf] {unit}")
        if not (self.walk_step >= 0 and self.walk_step < float("inf")):
            raise ValueError(
                f"RecursiveOptions.walk_step = {self.walk_step!r}: must be in [0, inf) m"
            )
        if not (self.edge_gap_floor >= 0 and self.edge_gap_floor < float("inf")):
            raise ValueError(
                f"RecursiveOptions.edge_gap_floor = {self.edge_gap_floor!r}: must be in [0, inf) m"
            )
        if not (isinstance(self.solve_every, int) and self.solve_every >= 1):
            raise ValueError(
                f"RecursiveOptions.solve_every = {self.solve_every!r}: must be an int >= 1"
            )
        if not (self.mismatch_time >= 0 and self.mismatch_time < float("inf")):
            raise ValueError(
                f"RecursiveOptions.mismatch_time = {self.mismatch_time!r}: must be in [0, inf) s"
            )


TWIST_GAIN = 0.004
"""The value of a twist path (omega, v) that a case turns on (they are off by default).
Measured on issue 9's comparison cases (noise, no walk, 3 s, from 20 deg / 2 cm / +30 %,
default options, 4 noise keys each; final errors) at omega = v = 0.001 / 0.002 / 0.004 /
0.008 / 0.016:
3 faces rotating 10 deg/s: 2.0-2.2 / 0.8-1.2 / 0.5-0.8 / 0.3-0.8 / 0.2-0.8 deg;
3 faces translating 5 mm/s: 2.2-2.8 / 1.7-2.6 / 0.6-1.0 / 0.2-1.4 / 0.5-1.7 mm;
3 faces stationary: 1.3-2.0 / 0.3-0.6 / 0.2-0.8 / 0.5-0.7 / 0.4-1.4 deg;
2 faces rotating: 1.0-2.0 / 0.3-0.9 / 0.2-0.5 / 0.1-0.7 / 0.3-1.0 deg;
1 face stationary: 0.7-2.5 / 1.0-3.1 / 1.3-4.6 / 1.6-6.9 / 2.6-11 deg.
(Twist paths off: 3 faces rotating 8.8-10.4 deg, translating 5.3-5.5 mm.) 0.004 is the
smallest value near the best for 2-3 moving faces; one face alone is poor at every value."""


def default_gains() -> obs.Gains:
    """Orientation, position and size through the screw. The twist paths (omega, v through
    the plane rates) are off: measured on the default scene (noise, walk, 8 seeds, 5 s), with
    omega = v = 0.02 the noisy plane rates made the estimate wander by up to 38 deg even
    without the walk; with them off, 0.09 deg median without the walk."""
    return obs.Gains(R=0.02, omega=0.0, alpha=0.0, p=0.02, v=0.0, a=0.0, s=0.02)


def options_from_dict(values: dict) -> RecursiveOptions:
    """RecursiveOptions from an `[observer_options]` table (unknown keys are errors)."""
    allowed = window_fit.OPTION_TYPES | {"time_constant": float, "settle_time": float}
    allowed |= {"gate_distance": float, "silhouette_rates": bool, "mismatch_time": float}
    allowed |= {"walk_step": float, "settled_angle": float, "settled_length": float}
    allowed |= {"solve_every": int, "trust_angle": float, "trust_length": float}
    allowed |= {"twist_paths": bool, "across_line_silhouettes": bool}
    allowed |= {"whitened_range_rows": bool, "row_gate": float}
    allowed |= {"edge_sigma_from_gap": bool, "edge_gap_floor": float}
    return _options.build(RecursiveOptions, _options.parse_table(values, allowed, "recursive"))


def check_config(config: obs.ObserverConfig) -> None:
    """Raise ValueError unless `config` can run this variant."""
    if config.options is not None and not isinstance(config.options, RecursiveOptions):
        raise ValueError(
            f"ObserverConfig.options = {type(config.options).__name__}: variant 'recursive' "
            "takes RecursiveOptions or None"
        )
    if config.window_size != 0:
        raise ValueError(
            f"ObserverConfig.window_size = {config.window_size}: variant 'recursive' keeps "
            "per-face statistics instead of a window; must be 0"
        )
    if config.predictions != "current":
        raise ValueError(
            f"ObserverConfig.predictions = {config.predictions!r}: variant 'recursive' "
            "predicts against the current estimate only ('current')"
        )


def _options_of(config: obs.ObserverConfig) -> RecursiveOptions:
    return config.options if config.options is not None else RecursiveOptions()


def _twist_paths_on(options: RecursiveOptions) -> bool:
    """Whether the program has the twist paths (None, undecided, keeps them)."""
    return options.twist_paths is not False


def resolve_config(config: obs.ObserverConfig, gains: obs.Gains) -> obs.ObserverConfig:
    """`observer.resolve_config`: `twist_paths` = None decided from `gains` (False where
    omega and v are concretely 0 everywhere, True otherwise; traced gains leave None, which
    keeps the paths). Raises ValueError for twist_paths = False with a concrete nonzero
    omega or v."""
    options = _options_of(config)
    twist_gains = {"omega": gains.omega, "v": gains.v}
    if any(isinstance(g, jax.core.Tracer) for g in twist_gains.values()):
        return config
    nonzero = [name for name, g in twist_gains.items() if np.any(np.asarray(g) != 0)]
    if options.twist_paths is False and nonzero:
        raise ValueError(
            f"Gains.{nonzero[0]} is nonzero but RecursiveOptions.twist_paths = False leaves "
            "the twist paths out: set twist_paths = true (or leave it unset) or the gain to 0"
        )
    if options.twist_paths is not None:
        return config
    resolved = dataclasses.replace(options, twist_paths=bool(nonzero))
    return dataclasses.replace(config, options=resolved)


def _clipped_norm(vector, limit):
    """vector scaled to norm <= limit (unchanged below it; a finite gradient at 0)."""
    squared = jnp.sum(vector * vector)
    safe = jnp.where(squared > 0, squared, 1.0)
    scale = jnp.minimum(1.0, limit * jax.lax.rsqrt(safe))
    return vector * jnp.where(squared > 0, scale, 1.0)


def _trusted(solution, options: RecursiveOptions):
    """The full correction (theta, dp, ds) with |theta| <= `trust_angle` and |(dp, ds)| <=
    `trust_length`: a solve from few points can say anything."""
    if options.trust_angle == float("inf") and options.trust_length == float("inf"):
        return solution
    theta = _clipped_norm(solution[:3], options.trust_angle)
    rest = _clipped_norm(solution[3:], options.trust_length)
    return jnp.concatenate([theta, rest])


def edge_line_step(config: obs.ObserverConfig) -> int:
    """`observer.edge_line_step`: one revolution (`config.n_scans`) with
    `RecursiveOptions.across_line_silhouettes`, 0 without."""
    return config.n_scans if _options_of(config).across_line_silhouettes else 0


def block_size(config: obs.ObserverConfig) -> int:
    """`observer.update_block`: the run engine passes `solve_every` update rays an update."""
    return _options_of(config).solve_every


class RecursiveState(eqx.Module):
    """The variant's carry (`ObserverState.variant_state`).

    Attributes:
        step: the update step the ages refer to (int32; -1 before the first update).
        mismatch: 1 - `window_fit.fit_gate` of the latest updates' correction, averaged over
            `mismatch_time` (1 at first).
        correction: (7,) that average of the full corrections (theta, dp, ds).
        run_length: update rays in a row (consecutive steps) before the latest one (int32).
        faces: FaceMoments of the face points.
        edges: EdgeMoments of the silhouette rows.
        lines: the whitened range rows (`jaxscan.line_rows`; empty without
            `whitened_range_rows`).
        pending_present: the silhouette after the latest update ray was seen (bool).
        pending_origin, pending_direction: (3,) its mid-ray in {F} (m, unit).
        pending_step: the step of that update ray (int32).
        pending_origin_gap, pending_direction_gap: (3,) its pair's gap in {F}
            (`observer.EdgeRays.origin_gaps`).
    """

    step: Int[Array, ""]
    mismatch: Float[Array, ""]
    correction: Float[Array, "7"]
    run_length: Int[Array, ""]
    faces: FaceMoments
    edges: EdgeMoments
    lines: line_rows.LineRows
    pending_present: Bool[Array, ""]
    pending_origin: Float[Array, "3"]
    pending_direction: Float[Array, "3"]
    pending_step: Int[Array, ""]
    pending_origin_gap: Float[Array, "3"]
    pending_direction_gap: Float[Array, "3"]


def initial_variant_state(config: obs.ObserverConfig, dtype) -> RecursiveState:
    """Empty statistics (`observer.init_state` calls this)."""
    n_slots = config.target.triangles.shape[0]
    zeros = jnp.zeros
    # Without the twist paths only the age^0 sums are read (the rate fit needs the others).
    on = _twist_paths_on(_options_of(config))
    face_powers = FACE_AGE_POWERS if on else 1
    edge_powers = 3 if on else 1
    return RecursiveState(
        step=jnp.asarray(-1, jnp.int32),
        mismatch=jnp.ones((), dtype),
        correction=zeros((7,), dtype),
        run_length=jnp.asarray(0, jnp.int32),
        faces=FaceMoments(
            weight=zeros((face_powers, n_slots), dtype),
            point=zeros((face_powers, n_slots, 3), dtype),
            scatter=zeros((face_powers, n_slots, 3, 3), dtype),
        ),
        edges=EdgeMoments(
            weight=zeros((edge_powers,), dtype),
            information=zeros((edge_powers, 7, 7), dtype),
            vector=zeros((edge_powers, 7), dtype),
        ),
        lines=line_rows.empty(dtype),
        pending_present=jnp.asarray(False),
        pending_origin=zeros((3,), dtype),
        pending_direction=zeros((3,), dtype),
        pending_step=jnp.asarray(-1, jnp.int32),
        pending_origin_gap=zeros((3,), dtype),
        pending_direction_gap=zeros((3,), dtype),
    )


def block_gains(gains: obs.Gains, count: Float[Array, ""]) -> obs.Gains:
    """Each gain g as the fraction that `count` updates of gain g apply together to a
    correction that stays put between them: 1 - (1 - g)^count (g itself for count = 1;
    gains above 1 are taken as 1). Differentiable in g."""

    def one(gain):
        kept = 1.0 - jnp.minimum(gain, 1.0)
        return 1.0 - kept**count

    return jax.tree.map(one, gains)


def _new_points(at_step: obs.ObserverState, inputs: obs.UpdateInputs, config, faces: Faces):
    """The block's rays ii (K,) in {B} of X[ii], each at its own step (the estimate
    propagated from `at_step` with its motion): body-frame points (K,3), whether each
    counts (K,), its face (K,), its direction in {B} (K,3), and where the estimate predicts
    it (K,3) and how much farther it was measured (K,) (m; 0 where it does not count)."""
    poses = window_fit.window_poses(at_step.estimate, at_step.step, inputs.step, config.dt)
    transposed = jnp.swapaxes(poses[:, :3, :3], -1, -2)
    origins = matvec(transposed, inputs.origins[:, 0] - poses[:, :3, 3])
    directions = matvec(transposed, inputs.directions[:, 0])
    hits = raycast(
        origins, directions, at_step.size * config.target.vertices, config.target.triangles
    )
    measured = inputs.measured[:, 0]
    if config.bias_model is not None:
        measured = obs.compensate_bias(measured, hits.incidence, config.bias_model)
    present = jnp.isfinite(measured) & hits.hit & inputs.active
    safe = jnp.where(present, measured, 0.0)
    face = faces.label[jnp.maximum(hits.triangle, 0)]
    predicted_range = jnp.where(present, hits.range, 0.0)
    predicted = origins + predicted_range[:, None] * directions
    difference = safe - predicted_range
    return origins + safe[:, None] * directions, present, face, directions, predicted, difference


def _gate(moments: FaceMoments, points, face, faces: Faces, options: RecursiveOptions):
    """Whether each of `points` (K,3) lies within `gate_distance` of its face's fitted plane
    (true while the face holds less than `min_face_points` of weight)."""
    planes = face_planes(moments, faces.normal, options.flat_length)
    residual = jnp.sum(planes.normal[face] * (points - planes.centroid[face]), axis=-1)
    young = moments.weight[0, face] < options.min_face_points
    return young | (jnp.abs(residual) <= options.gate_distance)


def _run_lengths(steps, active, state: RecursiveState):
    """Update rays in a row (consecutive steps) before each of the block's rays (K,) int32,
    continuing the previous block's count."""
    previous = jnp.concatenate([state.step[None], steps[:-1]])
    run_start = (steps != previous + 1) | ~active
    position = jnp.arange(steps.shape[0], dtype=jnp.int32)
    latest_break = jax.lax.cummax(jnp.where(run_start, position, -1))
    carried = state.run_length + 1 + position
    return jnp.where(latest_break >= 0, position - latest_break, carried).astype(jnp.int32)


def _edge_rows(at_step, inputs, state: RecursiveState, faces, config, options):
    """The silhouette rows that become known in the block: the mid-ray before each ray, the
    one after each ray but the last active one (known by the next ray's step), and the one
    pending after the previous block's last ray, each in {B} at its ray's step. Returns
    (jacobian (E,7), error (E,), weight (E,), step (E,)) with E = 2K + 1, and the new
    pending (present, origin, direction, step)."""
    edges = inputs.edges
    count = jnp.sum(inputs.active)
    position = jnp.arange(inputs.step.shape[0])
    known_after = inputs.active & (position < count - 1)
    # Column 2, where present: the across-line edge (the previous revolution's ray at the
    # same mirror step, `observer.edge_rays`), known on arrival like column 0.
    columns = edges.present.shape[1]
    origins = jnp.concatenate(
        [edges.origins[:, c] for c in range(columns)] + [state.pending_origin[None]]
    )
    directions = jnp.concatenate(
        [edges.directions[:, c] for c in range(columns)] + [state.pending_direction[None]]
    )
    arrived = [edges.present[:, 0] & inputs.active, edges.present[:, 1] & known_after]
    if columns > 2:
        arrived.append(edges.present[:, 2] & inputs.active)
    present = jnp.concatenate(arrived + [state.pending_present[None]])
    # Each row in {B} at its rays' mean time: the across-line pair is a revolution apart.
    row_steps = [inputs.step, inputs.step]
    if columns > 2:
        row_steps.append((inputs.step + edges.known_at[:, 2]) // 2)
    steps = jnp.concatenate(row_steps + [state.pending_step[None]])
    gap_sigma = options.edge_sigma_from_gap and options.silhouette_distance
    scales = edges.run_scale if gap_sigma else edges.sigma_scale
    sigma_scale = jnp.concatenate(
        [scales[:, c] for c in range(columns)] + [jnp.ones(1, scales.dtype)]
    )
    origin_gaps = jnp.concatenate(
        [edges.origin_gaps[:, c] for c in range(columns)] + [state.pending_origin_gap[None]]
    )
    direction_gaps = jnp.concatenate(
        [edges.direction_gaps[:, c] for c in range(columns)] + [state.pending_direction_gap[None]]
    )
    poses = window_fit.window_poses(at_step.estimate, at_step.step, steps, config.dt)
    transposed = jnp.swapaxes(poses[:, :3, :3], -1, -2)
    body_origins = matvec(transposed, origins - poses[:, :3, 3])
    body_directions = matvec(transposed, directions)
    # The pair's gap in {B}, each of its rays put there at its own step: a revolution apart
    # (the across-line pair) a moving target has moved between them.
    ray_steps = jnp.concatenate([inputs.step] * columns + [state.pending_step[None]])
    neighbour_steps = jnp.concatenate(
        [edges.known_at[:, c] for c in range(columns)] + [state.pending_step[None] + 1]
    )
    ends = []
    for sign, end_steps in ((-0.5, ray_steps), (0.5, neighbour_steps)):
        end_poses = window_fit.window_poses(at_step.estimate, at_step.step, end_steps, config.dt)
        end_transposed = jnp.swapaxes(end_poses[:, :3, :3], -1, -2)
        end_origins = origins + sign * origin_gaps
        ends.append(
            (
                matvec(end_transposed, end_origins - end_poses[:, :3, 3]),
                matvec(end_transposed, directions + sign * direction_gaps),
            )
        )
    # Not stopped: the sigma follows the estimate (the exact derivative of the run, below).
    gaps = (ends[1][0] - ends[0][0], ends[1][1] - ends[0][1])
    # The exact derivative of the run (the weight is computed once, on arrival): with the
    # weight's gradient stopped, d/ds and d/dp of a run were 15-23 % off central differences.
    jacobian, error, weight = window_fit.silhouette_chords(
        body_origins,
        body_directions,
        present,
        faces,
        at_step.size,
        options,
        weight_gradient=True,
        target=config.target,
        sigma_scale=sigma_scale,
        gaps=gaps if gap_sigma else None,
        gap_floor=options.edge_gap_floor,
    )
    if not options.silhouette_orientation:
        jacobian = jacobian.at[:, :3].set(0.0)
    last = jnp.maximum(count - 1, 0)
    has_last = count > 0
    pending = (
        jnp.where(has_last, edges.present[last, 1], state.pending_present),
        jnp.where(has_last, edges.origins[last, 1], state.pending_origin),
        jnp.where(has_last, edges.directions[last, 1], state.pending_direction),
        jnp.where(has_last, inputs.step[last], state.pending_step).astype(jnp.int32),
        jnp.where(has_last, edges.origin_gaps[last, 1], state.pending_origin_gap),
        jnp.where(has_last, edges.direction_gaps[last, 1], state.pending_direction_gap),
    )
    return jacobian, error, weight, steps, pending


def update(
    previous: obs.ObserverState,
    at_step: obs.ObserverState,
    inputs: obs.UpdateInputs,
    config: obs.ObserverConfig,
    gains: obs.Gains,
) -> obs.ObserverState:
    """X[L+1] from X[L] (`at_step`, L the step of the block's last active ray) and a block
    of update rays (`inputs` with a leading axis K = `solve_every`, `observer.block_step`): the rays
    enter the statistics, then one solve and correction (module docstring)."""
    del previous
    options = _options_of(config)
    dtype = at_step.estimate.S.dtype
    gains = jax.tree.map(lambda gain: jnp.asarray(gain, dtype), gains)
    faces = mesh_faces(config.target)
    state = at_step.variant_state
    now = at_step.step
    count = jnp.sum(inputs.active)

    # The statistics, re-referenced to this block's last ray and forgotten over the time.
    elapsed = jnp.where(state.step >= 0, now - state.step, 0).astype(dtype) * config.dt
    rate = 1.0 / options.time_constant + state.mismatch / options.settle_time
    face_moments = decay(shift_moments(state.faces, elapsed), jnp.exp(-elapsed * rate))
    edge_moments = decay(shift_moments(state.edges, elapsed), jnp.exp(-elapsed * rate))
    lines = state.lines

    # The new rays, gated against their faces' planes, enter at their ages tau <= 0 with
    # the forgetting of those ages.
    points, present, face, body_directions, predicted, difference = _new_points(
        at_step, inputs, config, faces
    )
    accept = present & _gate(face_moments, points, face, faces, options)
    age = jnp.where(inputs.active, inputs.step - now, 0).astype(dtype) * config.dt
    weight = jnp.where(accept, jnp.exp(age * rate), 0.0)
    # The surface walk grows along a scan line from where it reached the target: a ray k
    # steps in carries k walk steps of variance, so its weight is 1 / (1 + k a^2 / sigma^2).
    run_length = _run_lengths(inputs.step, inputs.active, state)
    # The walk is modelled only once the estimate fits (1 - mismatch): while it is far off,
    # the rays nearest the silhouette, which its model favours, are the likeliest to be
    # assigned to the wrong face.
    misfit = jnp.sum(state.correction[:3] ** 2) / options.settled_angle**2
    misfit = misfit + jnp.sum(state.correction[3:] ** 2) / options.settled_length**2
    settled = jnp.where(state.step >= 0, jnp.exp(-misfit), 0.0)
    if options.whitened_range_rows:
        # Rows enter the generalised least squares in proportion to `settled` (the plane
        # rows stand in for the rest, below): rows put into {B} by an estimate far off are
        # assigned to the wrong faces near the edges and linearised far from the truth.
        lines, _ = line_rows.add_rows(
            line_rows.decay(lines, jnp.exp(-elapsed * rate)),
            predicted,
            difference,
            body_directions,
            faces.normal[face],
            faces.offset[face],
            at_step.size,
            inputs.step,
            accept,
            weight * settled,
            run_length,
            config.n_scans,
            options.walk_step**2 * settled,
            options.range_sigma**2,
            options.row_gate,
        )
    if options.walk_step > 0:
        ratio = (options.walk_step / options.range_sigma) ** 2 * settled
        weight = weight / (1.0 + ratio * run_length.astype(dtype))
    twist_paths = _twist_paths_on(options)
    # (n, K): the age powers the face sums keep (FACE_AGE_POWERS, or 1 without twist paths).
    powers = jnp.stack([age**k for k in range(state.faces.weight.shape[0])])
    onehot = (face[:, None] == jnp.arange(faces.label.shape[0])).astype(dtype)  # (K, T)
    weighted = powers[:, :, None] * (weight[:, None] * onehot)[None]  # (3, K, T)
    outer = points[:, :, None] * points[:, None, :]  # (K, 3, 3)
    face_moments = FaceMoments(
        weight=face_moments.weight + jnp.sum(weighted, axis=1),
        point=face_moments.point + jnp.einsum("akt,ki->ati", weighted, points),
        scatter=face_moments.scatter + jnp.einsum("akt,kij->atij", weighted, outer),
    )
    use_edges = options.edges and inputs.edges is not None
    if use_edges:
        jacobian, error, edge_weight, edge_steps, pending = _edge_rows(
            at_step, inputs, state, faces, config, options
        )
        edge_age = (edge_steps - now).astype(dtype) * config.dt
        edge_weight = edge_weight * jnp.exp(jnp.minimum(edge_age, 0.0) * rate)
        edge_age = jnp.where(edge_weight > 0, edge_age, 0.0)
        edge_powers = jnp.stack([jnp.ones_like(edge_age), edge_age, edge_age * edge_age])
        edge_powers = edge_powers[: state.edges.weight.shape[0]]
        rows = (edge_powers * edge_weight[None])[:, :, None] * jacobian[None]  # (3, E, 7)
        edge_moments = EdgeMoments(
            weight=edge_moments.weight + jnp.sum(edge_powers * edge_weight[None], axis=1),
            information=edge_moments.information + jnp.einsum("aei,ej->aij", rows, jacobian),
            vector=edge_moments.vector + jnp.einsum("aei,e->ai", rows, error),
        )
    else:
        pending = (
            state.pending_present,
            state.pending_origin,
            state.pending_direction,
            state.pending_step,
            state.pending_origin_gap,
            state.pending_direction_gap,
        )

    # Each gain as the fraction that `count` per-ray updates would apply together.
    solve_gains = block_gains(gains, count.astype(dtype))
    # The robust variant's least squares, from the sums.
    planes = face_planes(face_moments, faces.normal, options.flat_length)
    used = planes.weight >= options.min_face_points
    weight = jnp.where(used, planes.weight, 0.0)
    system, rhs = window_fit.pose_rows(at_step, planes, faces, weight, config, options)
    if options.whitened_range_rows:
        # The plane rows stand in while the estimate has not settled (module docstring).
        line_system, line_rhs = line_rows.pose_system(lines.information, at_step.size)
        system = line_system + (1.0 - settled) * system
        rhs = line_rhs + (1.0 - settled) * rhs
    active = window_fit.active_unknowns(gains, dtype)
    if use_edges:
        system = system + edge_moments.information[0] * active[:, None] * active[None, :]
        rhs = rhs + edge_moments.vector[0] * active
    solution = window_fit.solve_pose(system, rhs, active, planes, weight, options, solve_spd)
    solution = _trusted(solution, options)
    if twist_paths:
        rates = face_rates(
            face_moments,
            planes,
            faces.normal,
            options.flat_length,
            options.rate_time,
        )
        twist_system, twist_rhs = window_fit.plane_rate_rows(rates, planes, faces, weight, options)
    if twist_paths and use_edges and options.silhouette_rates:
        # Silhouettes inform v only (window_fit.twist_error): rows tau J_p about their mean
        # age, residuals after this update's correction.
        total = jnp.maximum(edge_moments.weight[0], 1e-12)
        mean_age = edge_moments.weight[1] / total
        information = edge_moments.information * active[:, None] * active[None, :]
        vector = edge_moments.vector * active
        centred = information[2] - 2.0 * mean_age * information[1]
        centred = centred + mean_age**2 * information[0]
        first = information[1] - mean_age * information[0]
        rate_rhs = vector[1] - mean_age * vector[0] - matvec(first, solution)
        twist_system = twist_system.at[3:, 3:].add(centred[3:6, 3:6])
        twist_rhs = twist_rhs.at[3:].add(rate_rhs[3:6])
    if twist_paths:
        twist_error = window_fit.solve_twist(
            twist_system, twist_rhs, planes, weight, options, solve_spd
        )
    else:
        twist_error = jnp.zeros((6,), dtype)
    new_state, applied, twist_step = window_fit.correct(
        at_step, at_step.step, solution, twist_error, config, options, solve_gains
    )

    # The correction moves every stored point (and silhouette row) by the same map.
    correction_rotation = so3_exp(applied[:3])
    face_moments = rigid_transform(face_moments, correction_rotation, applied[3:6])
    if options.whitened_range_rows:
        lines = line_rows.transform(lines, correction_rotation, applied[3:6])
    if twist_paths:
        face_moments = twist_transform(face_moments, twist_step[:3], twist_step[3:])
    if use_edges:
        vector = edge_moments.vector - matvec(edge_moments.information, applied)
        if twist_paths:
            twist_delta = jnp.concatenate([twist_step, jnp.zeros((1,), dtype)])
            later = matvec(edge_moments.information[1:], twist_delta)  # (2, 7)
            vector = vector - jnp.concatenate([later, jnp.zeros((1, 7), dtype)])
        edge_moments = eqx.tree_at(lambda m: m.vector, edge_moments, vector)

    # The misfit that drives the settling forgetting, from the corrections averaged over
    # `mismatch_time`: noise averages out of it, a persistent misfit does not.
    if options.mismatch_time > 0:
        blend = jnp.where(
            state.step >= 0, -jnp.expm1(-elapsed / options.mismatch_time), jnp.ones((), dtype)
        )
        correction = state.correction + blend * (solution - state.correction)
    else:
        correction = solution
    last = jnp.maximum(count - 1, 0)
    variant_state = RecursiveState(
        step=jnp.asarray(now, jnp.int32),
        mismatch=1.0 - window_fit.fit_gate(correction, options),
        correction=correction,
        run_length=run_length[last],
        faces=face_moments,
        edges=edge_moments,
        lines=lines,
        pending_present=pending[0],
        pending_origin=pending[1].astype(dtype),
        pending_direction=pending[2].astype(dtype),
        pending_step=pending[3],
        pending_origin_gap=pending[4].astype(dtype),
        pending_direction_gap=pending[5].astype(dtype),
    )
    return eqx.tree_at(lambda s: s.variant_state, new_state, variant_state)
