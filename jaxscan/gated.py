"""Exact sparse measurement and separation: noise and Algorithm 3 only where they can matter.

`simulate.measure` draws noise for every step and `simulate.identify` runs Algorithm 3 over
all n steps, but in the default scene only the ~900 steps on the cube (0.5 m) of the 36571
steps of a 1 s sweep have a true range anywhere near the observer's gate (r_max = 1 m,
delta_max = 0.1 m): the room's walls (>= 2 m) are "far". This module computes, once per
ground truth and on the host, the set of *relevant* steps (`gate_steps`); then per noise key
the measured ranges at those steps only (`measure_gated`), bit for bit equal to
`simulate.measure(...)[steps]`, and the flags c of Algorithm 3 on the compressed sequence
(`identify_gated`), equal to `simulate.identify(scenario, simulate.measure(...))[steps]`.
The dense flags are false at every step outside the set.

Exactness of the noise
----------------------
`noise.sample` draws z = `jax.random.normal(key_normal, (n_lines, n_scans))` and the walk's
signs `jax.random.rademacher(key_walk, (n_lines, n_scans), int32)`. With the threefry2x32
PRNG in its partitionable form (`jax_threefry_partitionable`, the default of the pinned
jax 0.10.1), the bits of the element with flat index i are threefry2x32(key, (hi(i), lo(i)))
with (hi, lo) the two 32-bit halves of i, independent of the other elements; the flat index
of (line, col) is line * n_scans + col, which is the step. `random_bits_at`, `uniform_at`,
`normal_at` and `rademacher_at` evaluate exactly those bits and the same float operations
as `jax.random.bits/uniform/normal/rademacher` at given flat indices only (through the
internal `threefry2x32_p` primitive; `tests/test_gated.py` proves bit equality with the
public functions, so a change of jax would be caught). Note that `rademacher` draws a
`bernoulli(p=0.5)` whose uniform has the *default* float dtype: its signs differ between
`jax_enable_x64` on and off, and `rademacher_at` follows the setting at trace time as jax
does.

Bit equality needs the same compiled arithmetic: XLA on CPU contracts a multiply feeding an
add in one fusion into a fused multiply-add (e.g. `floats * (maxval - minval) + minval` in
`jax.random.uniform`, the Horner steps of the noise polynomials, `sigma z + ...`), so an
op-by-op (un-jitted) evaluation can differ from the jitted one by an ulp. The HLO is not
the whole story: the contraction is decided by LLVM's x86 instruction selection inside each
fused loop, and with identical HLO float operations a rank-1 loop over K left the last
Horner step of the mean polynomial (mu = q r + a_00) as a separate multiply and add where
the rank-2 (n_lines, n_scans) loop of `measure` fused it (1 ulp at ~5% of the steps). So
`measure_gated` evaluates the noise on a (K/128, 128) layout, which matched the dense draw
bit for bit both unbatched and under `vmap` in every test. (The dense `measure` itself is
not invariant under `vmap`: batched and unbatched runs differed by 1 ulp at 1-2 of the 931
cube steps of the benchmark.) The samplers here are jitted like jax's own, and
`measure_gated` is an `equinox.filter_jit` (`simulate` always runs `measure` under jit);
the tests compare compiled against compiled.

The walk at a step is the sum of the signs since the start of its surface segment (a maximal
run of equal `truth.mesh` within one scan line, see `simulate.measure`). The relevant set is
a union of *whole* segments, so the segmented sum over the compressed sequence equals the
dense one.

Which steps are relevant
------------------------
For a step with finite true range r and incidence theta and no drop-out, the measured value
is m = r + mu(r, theta) + sigma(r, theta) z + walk_step W with two deterministic bounds:

* |z| <= Z_BOUND = 10: `jax.random.normal` maps a uniform u on a mantissa grid strictly
  inside (-1, 1) through sqrt(2) erfinv(u), so |z| never exceeds about 5.4 in float32 and
  8.3 in float64 (the test checks every float32 value and the float64 extremes);
* |W| <= k, the number of steps from the start of the step's segment to the step inclusive
  (W sums k signs +-1).

So m lies in [lo, hi] = r + mu -+ (Z_BOUND sigma + walk_step k + slack), where

    slack = 64 eps (|r| + sum|a_ij| r^i theta^j + Z_BOUND sum|b_ij| r^i theta^j
                    + walk_step k + 1)

(eps of the ranges' dtype) covers the rounding of the device's float arithmetic against the
host's float64 bound, and every threshold below is widened by 8 eps (|threshold| + 1). These
are worst-case bounds, not tail probabilities: the classification holds for every key.
(`gate_steps(..., walk_tail=c)` replaces |W| <= k by Hoeffding's min(k, c sqrt(k)), which
fails with probability <= 2 exp(-c^2/2) per step; it is for scenes whose long segments would
otherwise all be near, and is exact only up to that probability.) A step is

* *certainly missing* (never valid, a no-op of Algorithm 3): NaN true range or incidence,
  the drop-out rule (theta > dropout_incidence and r > dropout_range, evaluated in the
  dtype exactly as `noise.valid` does), or hi below / lo above the measurable interval
  [max(noise.r_min, scanner.r_min), min(noise.r_max, scanner.r_max)];
* *certainly far* (always valid and a reset of Algorithm 3 whatever its value): lo >
  r_max + delta_max (the observer's) and [lo, hi] inside the measurable interval. Its
  value forces c false and, becoming the last valid range, makes the next valid step
  toggle iff that step is <= r_max (|m - last| > delta_max then), exactly as any value
  above r_max + delta_max would;
* *near* otherwise.

The relevant set is every segment containing a near step. Between two consecutive relevant
entries the skipped steps are certainly missing or certainly far: the state of Algorithm 3
carries over unchanged when none of them is far and is reset (c false, last valid range some
value above r_max + delta_max) when one is; `GatedSteps.reset_before` records which.
`identify_gated` runs Algorithm 3 on the compressed sequence with those resets: after one,
the next valid entry toggles c when it is <= r_max (any far value is more than delta_max
above it) and is reset anyway when it is above r_max.

In the default scene the walls' lower bound is 1.4 m even with the walk bounded by the
longest segment (683 steps, 0.61 m), so only the cube's segments are relevant (931 steps of
36571 for 1 s). A nearer background makes whole wall segments relevant (a 3 m room, walls
at 1.5 m: 4166 of 9143 steps in 0.25 s, or the cube's 68 alone with walk_tail=10).

Fallbacks (still exact, not sparse): with `observer.range_assumption` False a far value can
toggle c, so every step with a finite true range is relevant and `reset_before` is all
false. Without noise (`scenario.noise is None`) the measured ranges are the true ranges: the
same rules apply with mu = sigma = walk = 0 and no segment expansion.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax._src import prng as _prng
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from jaxscan import noise as noise_lib
from jaxscan import observer as obs

__all__ = [
    "PAD_MULTIPLE",
    "Z_BOUND",
    "GatedSteps",
    "bits_to_normal",
    "bits_to_uniform",
    "dense_flags",
    "dense_returned",
    "gate_steps",
    "identify_gated",
    "identify_gated_from",
    "identify_state",
    "measure_gated",
    "normal_at",
    "rademacher_at",
    "random_bits_at",
    "uniform_at",
    "update_inputs",
    "update_inputs_at",
    "update_positions",
]

# Bound on |z| of `jax.random.normal` (deterministic, see the module docstring).
Z_BOUND = 10.0
# The compressed sequence's length is padded to a multiple of this (fewer compilations).
PAD_MULTIPLE = 128

_UINT_DTYPES = {8: jnp.uint8, 16: jnp.uint16, 32: jnp.uint32, 64: jnp.uint64}


# --------------------------------------------------------------------------- sampling


def _threefry_key(key: PRNGKeyArray) -> tuple[Array, Array]:
    """The two uint32 words of a scalar threefry2x32 key (typed or raw)."""
    if not jax.config.jax_threefry_partitionable:
        raise NotImplementedError(
            "jaxscan.gated samples at given indices only for jax_threefry_partitionable=True "
            "(the default): the other layout's bits depend on the whole shape"
        )
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        # A raw uint32 key is interpreted with the default implementation, as jax.random does.
        key = jax.random.wrap_key_data(key)
    impl = str(jax.random.key_impl(key))
    if impl != "threefry2x32":
        raise ValueError(f"jaxscan.gated: PRNG implementation {impl!r}: only threefry2x32")
    if key.shape != ():
        raise ValueError(f"jaxscan.gated: a single key is needed, got shape {key.shape} (vmap)")
    data = jax.random.key_data(key)
    return data[0], data[1]


@functools.partial(jax.jit, static_argnames=("bit_width",))
def random_bits_at(
    key: PRNGKeyArray, index: Int[ArrayLike, "*shape"], bit_width: int = 32
) -> Array:
    """The bits `jax.random.bits(key, shape, uint{bit_width})` holds at flat indices `index`.

    Arguments:
        key: a scalar threefry2x32 key (typed or raw uint32 (2,)).
        index: flat (row-major) indices into the full draw's shape, any shape, >= 0.
        bit_width: 8, 16, 32 or 64 (64 needs x64 enabled).
    Returns:
        Unsigned integers of `bit_width` bits, of `index`'s shape.
    """
    if bit_width not in _UINT_DTYPES:
        raise ValueError(f"random_bits_at: bit_width = {bit_width!r}: allowed 8, 16, 32, 64")
    k1, k2 = _threefry_key(key)
    index = jnp.asarray(index)
    if not jnp.issubdtype(index.dtype, jnp.integer):
        raise ValueError(f"random_bits_at: index must be integers, got {index.dtype}")
    # The counter of element i is the uint64 i as (high, low) uint32 halves.
    lo = index.astype(jnp.uint32)
    if index.dtype.itemsize > 4:
        hi = lax.shift_right_logical(index, jnp.asarray(32, index.dtype)).astype(jnp.uint32)
    else:
        hi = jnp.zeros(index.shape, jnp.uint32)
    bits1, bits2 = _prng.threefry2x32_p.bind(k1, k2, hi, lo)
    dtype = _UINT_DTYPES[bit_width]
    if bit_width == 64:
        bits_hi = lax.convert_element_type(bits1, dtype)
        bits_lo = lax.convert_element_type(bits2, dtype)
        return lax.shift_left(bits_hi, jnp.asarray(32, dtype=dtype)) | bits_lo
    if bit_width == 32:
        return bits1 ^ bits2
    return lax.convert_element_type(bits1 ^ bits2, dtype)


@functools.partial(jax.jit, static_argnames=("dtype",))
def uniform_at(
    key: PRNGKeyArray,
    index: Int[ArrayLike, "*shape"],
    dtype=jnp.float32,
    minval: float = 0.0,
    maxval: float = 1.0,
) -> Float[Array, "*shape"]:
    """`jax.random.uniform(key, shape, dtype, minval, maxval)` at flat indices `index`.

    The same operations as `jax._src.random._uniform`: the top mantissa bits under the
    exponent of 1.0, minus 1, scaled to [minval, maxval), floored at minval.
    """
    dtype = jnp.dtype(dtype)
    finfo = jnp.finfo(dtype)
    nbits, nmant = finfo.bits, finfo.nmant
    if nbits not in (8, 16, 32, 64):
        raise ValueError(f"uniform_at: dtype {dtype}: only 8, 16, 32 or 64 bit floats")
    rng_bits = nbits if nmant >= 8 else 8
    return bits_to_uniform(random_bits_at(key, index, rng_bits), dtype, minval, maxval)


@functools.partial(jax.jit, static_argnames=("dtype",))
def bits_to_uniform(
    bits: Array, dtype=jnp.float32, minval: float = 0.0, maxval: float = 1.0
) -> Float[Array, "*shape"]:
    """The floats `jax.random.uniform` makes of random `bits` (uint of the dtype's width, or
    uint8 for floats with fewer than 8 mantissa bits)."""
    dtype = jnp.dtype(dtype)
    finfo = jnp.finfo(dtype)
    nbits, nmant = finfo.bits, finfo.nmant
    rng_bits = nbits if nmant >= 8 else 8
    uint_dtype = _UINT_DTYPES[nbits]
    if rng_bits != nbits:
        bits = lax.convert_element_type(bits, uint_dtype)
    minval = lax.convert_element_type(minval, dtype)
    maxval = lax.convert_element_type(maxval, dtype)
    float_bits = lax.shift_right_logical(bits, jnp.array(rng_bits - nmant, uint_dtype))
    one_bits = jnp.asarray(np.array(1.0, dtype).view(uint_dtype), dtype=uint_dtype)
    float_bits = lax.bitwise_or(float_bits, one_bits)
    floats = lax.bitcast_convert_type(float_bits, dtype) - jnp.array(1.0, dtype)
    return lax.max(minval, floats * (maxval - minval) + minval)


@functools.partial(jax.jit, static_argnames=("dtype",))
def normal_at(
    key: PRNGKeyArray, index: Int[ArrayLike, "*shape"], dtype=jnp.float32
) -> Float[Array, "*shape"]:
    """`jax.random.normal(key, shape, dtype)` (real dtype) at flat indices `index`:
    sqrt(2) erfinv(u), u uniform on [nextafter(-1, 0), 1)."""
    dtype = jnp.dtype(dtype)
    finfo = jnp.finfo(dtype)
    rng_bits = finfo.bits if finfo.nmant >= 8 else 8
    return bits_to_normal(random_bits_at(key, index, rng_bits), dtype)


@functools.partial(jax.jit, static_argnames=("dtype",))
def bits_to_normal(bits: Array, dtype=jnp.float32) -> Float[Array, "*shape"]:
    """The floats `jax.random.normal` makes of random `bits` (see `bits_to_uniform`)."""
    dtype = jnp.dtype(dtype)
    lo = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype), dtype=dtype)
    hi = np.array(1.0, dtype)
    u = bits_to_uniform(bits, dtype, lo, hi)
    return lax.mul(np.array(np.sqrt(2), dtype), lax.erf_inv(u))


@functools.partial(jax.jit, static_argnames=("dtype",))
def rademacher_at(key: PRNGKeyArray, index: Int[ArrayLike, "*shape"], dtype=jnp.int32) -> Array:
    """`jax.random.rademacher(key, shape, dtype)` at flat indices `index`: +-1.

    jax draws `bernoulli(key, 0.5)`, i.e. a uniform of the default float dtype (float64 with
    x64 enabled, float32 otherwise) compared with 0.5; so does this, at trace time.
    """
    p = jnp.asarray(0.5)
    u = uniform_at(key, index, p.dtype)
    samples = (u < p).astype(dtype)
    return (2 * samples - 1).astype(dtype)


# --------------------------------------------------------------------------- relevant steps


class GatedSteps(eqx.Module):
    """The relevant steps of one ground truth (`gate_steps`), and how to skip the rest.

    Arguments (n = n_steps, K = the padded number of relevant steps, a multiple of 128):
        steps: (K,) int32 relevant step indices, ascending; padding entries hold n.
        position: (n,) int32 compressed position of every step, -1 where not relevant.
        segment_start: (K,) bool, where the surface walk restarts in the compressed
            sequence (the first step of a segment; true at padding).
        reset_before: (K,) bool, a certainly-far step lies between the previous entry (or the
            start) and this one, so Algorithm 3's state is reset there (false at padding).
        count: () int32, the number of real (not padding) entries (an array, not static,
            so ground truths padded to one K share compiled programs; `n_relevant` is it as
            an int, outside jit).
        n_steps: n (static).
        far_after: () bool, a certainly-far step lies after the last entry (or anywhere,
            with no entry): a run cut into time segments resets Algorithm 3's state at the
            end of this one (`jaxscan.segmented`).
        far: (n,) bool, the steps off the set that certainly return a range (certainly
            far); the others off the set certainly return none (`dense_returned`). None
            where not computed.
    """

    steps: Int[Array, " K"]
    position: Int[Array, " n"]
    segment_start: Bool[Array, " K"]
    reset_before: Bool[Array, " K"]
    count: Int[Array, ""]
    n_steps: int = eqx.field(static=True)
    far_after: Bool[Array, ""] = eqx.field(default=False, converter=jnp.asarray)
    far: Bool[Array, " n"] | None = None

    @property
    def n_relevant(self) -> int:
        """The number of real entries, as a Python int (not under jit)."""
        return int(self.count)


def _poly_np(c: np.ndarray, r: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """sum_{i+j<=4} c_ij r^i theta^j in float64 (host), powers formed by products once
    (`**` per term cost most of `gate_steps`)."""
    out = np.zeros_like(r)
    r_power = np.ones_like(r)
    theta_powers = [np.ones_like(theta)]
    for _ in range(1, c.shape[1]):
        theta_powers.append(theta_powers[-1] * theta)
    for i in range(c.shape[0]):
        inner = np.zeros_like(r)
        for j in range(c.shape[1] - i):
            if c[i, j] != 0.0:
                inner += c[i, j] * theta_powers[j]
        out += inner * r_power
        r_power = r_power * r
    return out


def _segments(mesh: np.ndarray, n_scans: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment id (n,) and the 1-based position of each step within its segment (n,)."""
    n = mesh.shape[0]
    index = np.arange(n)
    start = np.ones(n, bool)
    start[1:] = (mesh[1:] != mesh[:-1]) | (index[1:] % n_scans == 0)
    segment = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    return segment, index - first[segment] + 1


def gate_steps(
    scenario, truth, *, walk_tail: float | None = None, size: int | None = None
) -> GatedSteps:
    """The relevant steps of a concrete ground truth (host side, NumPy).

    Arguments:
        scenario: the `simulate.Scenario` (scanner, noise model and observer settings used).
        truth: its concrete `simulate.GroundTruth` (n = scenario.n_steps).
        walk_tail: None (default): the walk's worst case |W| <= k, so the result is exact
            for every key. A number c > 0: the tighter |W| <= min(k, c sqrt(k)), which
            Hoeffding's inequality breaks with probability <= 2 exp(-c^2 / 2) per step
            (c = 10: < 4e-22; over 1e5 steps x 1e4 keys still < 4e-13); flags and measured
            values at the relevant steps are then exact unless that happens.
        size: the padded length K (a multiple of 128, at least the number of relevant
            steps), e.g. to share one compiled program between ground truths; None: the
            smallest multiple of 128 (at least 128).
    Returns:
        GatedSteps; the rules are in the module docstring.
    Raises:
        ValueError: under `jit`/`vmap`/`grad` (traced arguments: the set's size is static),
            when `truth` does not have n_steps steps, or for a bad `walk_tail`/`size`.
    """
    leaves = jax.tree.leaves((scenario.noise, truth))
    if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        raise ValueError(
            "gate_steps needs a concrete GroundTruth and noise model (it decides the static "
            "set of relevant steps on the host); call it outside jit/vmap/grad"
        )
    if walk_tail is not None and not walk_tail > 0:
        raise ValueError(f"gate_steps: walk_tail = {walk_tail!r}: must be > 0 or None")
    n = scenario.n_steps
    n_scans = scenario.scanner.n_scans
    ranges = np.asarray(truth.ranges)
    if ranges.shape != (n,):
        raise ValueError(f"gate_steps: truth.ranges has shape {ranges.shape}, expected ({n},)")
    dtype = np.dtype(noise_lib.float_dtype(truth.ranges, truth.incidence))
    r_dt = ranges.astype(dtype)
    theta_dt = np.asarray(truth.incidence).astype(dtype)
    r = r_dt.astype(np.float64)
    theta = theta_dt.astype(np.float64)
    mesh = np.asarray(truth.mesh)
    finite = np.isfinite(r) & np.isfinite(theta)
    r_safe = np.where(finite, r, 1.0)
    theta_safe = np.where(finite, theta, 0.0)
    eps = float(np.finfo(dtype).eps)
    segment, depth = _segments(mesh, n_scans)
    config = scenario.observer
    model = scenario.noise

    def widen_up(x: float) -> float:
        return x + 8 * eps * (abs(x) + 1.0)

    def widen_down(x: float) -> float:
        return x - 8 * eps * (abs(x) + 1.0)

    if model is None:
        # measure() returns the true ranges: no interval gate, no walk.
        lo = hi = r_safe
        missing = ~finite
        valid_surely = finite
    else:
        a = np.asarray(model.a, np.float64)
        b = np.asarray(model.b, np.float64)
        step = float(model.walk_step)
        mu = _poly_np(a, r_safe, theta_safe)
        floor = float(model.sigma_floor)
        sigma = np.maximum(_poly_np(b, r_safe, theta_safe), floor)
        if walk_tail is None:
            walk = step * depth
        else:
            walk = step * np.minimum(depth, walk_tail * np.sqrt(depth))
        scale = (
            np.abs(r_safe)
            + _poly_np(np.abs(a), np.abs(r_safe), np.abs(theta_safe))
            + Z_BOUND * (_poly_np(np.abs(b), np.abs(r_safe), np.abs(theta_safe)) + floor)
            + walk
            + 1.0
        )
        slack = 64 * eps * scale
        spread = Z_BOUND * sigma + walk + slack
        lo = r_safe + mu - spread
        hi = r_safe + mu + spread
        # The drop-out rule exactly as noise.valid evaluates it (in the dtype).
        dropout = (theta_dt > np.asarray(model.dropout_incidence).astype(dtype)) & (
            r_dt > np.asarray(model.dropout_range).astype(dtype)
        )
        r_low = max(float(model.r_min), float(scenario.scanner.r_min))
        r_high = min(float(model.r_max), float(scenario.scanner.r_max))
        outside = (hi < widen_down(r_low)) | (lo > widen_up(r_high))
        missing = ~finite | dropout | outside
        valid_surely = finite & ~dropout & (lo >= widen_up(r_low)) & (hi <= widen_down(r_high))

    if config.range_assumption:
        far = valid_surely & (lo > widen_up(config.r_max + config.delta_max))
        near = ~missing & ~far
    else:
        far = np.zeros(n, bool)
        near = finite
    if model is not None:
        # Whole surface segments, so that the walk's segmented sum is the dense one.
        near_segment = np.zeros(segment[-1] + 1, bool)
        near_segment[segment[near]] = True
        relevant = near_segment[segment]
    else:
        relevant = near

    steps = np.flatnonzero(relevant).astype(np.int32)
    count = steps.size
    smallest = max(PAD_MULTIPLE, -(-count // PAD_MULTIPLE) * PAD_MULTIPLE)
    if size is None:
        size = smallest
    elif not (isinstance(size, int) and size >= smallest and size % PAD_MULTIPLE == 0):
        raise ValueError(
            f"gate_steps: size = {size!r}: must be a multiple of {PAD_MULTIPLE} and at least "
            f"{smallest} ({count} relevant steps)"
        )
    # Certainly-far steps skipped before each entry: a cumulative count between entries.
    skipped_far = np.concatenate([[0], np.cumsum(far & ~relevant)])  # [i] = count in [0, i)
    previous = np.concatenate([[-1], steps[:-1]])
    reset = skipped_far[steps] - skipped_far[previous + 1] > 0
    first_of_segment = np.ones(count, bool)
    first_of_segment[1:] = segment[steps[1:]] != segment[steps[:-1]]
    position = np.full(n, -1, np.int32)
    position[steps] = np.arange(count, dtype=np.int32)
    far_after = skipped_far[n] - skipped_far[steps[-1] + 1 if count else 0] > 0
    pad = size - count
    return GatedSteps(
        steps=jnp.asarray(np.concatenate([steps, np.full(pad, n, np.int32)])),
        position=jnp.asarray(position),
        segment_start=jnp.asarray(np.concatenate([first_of_segment, np.ones(pad, bool)])),
        reset_before=jnp.asarray(np.concatenate([reset, np.zeros(pad, bool)])),
        n_steps=n,
        count=jnp.asarray(count, jnp.int32),
        far_after=jnp.asarray(far_after),
        far=jnp.asarray(far & ~relevant),
    )


# --------------------------------------------------------------------------- measure, identify


def _check_gated(scenario, gated: GatedSteps, name: str) -> None:
    if gated.n_steps != scenario.n_steps:
        raise ValueError(
            f"{name}: gated.n_steps = {gated.n_steps} differs from scenario.n_steps = "
            f"{scenario.n_steps}: gate_steps was given another scenario"
        )


@eqx.filter_jit
def measure_gated(
    scenario, truth, gated: GatedSteps, key: PRNGKeyArray, first_step: Int[ArrayLike, ""] = 0
) -> Float[Array, " K"]:
    """`simulate.measure(scenario, truth, key)[gated.steps]`, bit for bit, drawing the noise
    at the relevant steps only.

    Arguments:
        scenario: the `simulate.Scenario` given to `gate_steps`.
        truth: its `simulate.GroundTruth` (n steps).
        gated: `gate_steps(scenario, truth)`.
        key: one PRNG key (threefry2x32); `vmap` over a batch of keys.
        first_step: the global step of the truth's first step (int32 scalar, may be
            traced): the noise of local step k is the whole run's at step first_step + k,
            so a run cut into windows that start on scan lines (`jaxscan.segmented`) draws
            the same noise. The default 0: the truth is the whole run.
    Returns:
        (K,) measured ranges at `gated.steps`, m; NaN where missing and at padding.
    """
    _check_gated(scenario, gated, "measure_gated")
    steps = gated.steps

    def gather(x):
        # Padding entries (index n) read the NaN appended at the end.
        padded = jnp.concatenate([x, jnp.full((1,), jnp.nan, x.dtype)])
        return padded.at[steps].get(mode="promise_in_bounds")

    if scenario.noise is None:
        return gather(truth.ranges)
    model = scenario.noise
    size = steps.shape[0]
    # noise.surface_walk's segmented sum, over whole segments.
    key_normal, key_walk = jax.random.split(key)
    noise_index = steps + jnp.asarray(first_step, jnp.int32)
    signs = rademacher_at(key_walk, noise_index, jnp.int32)
    counts = jnp.cumsum(signs)
    index = jnp.arange(size, dtype=jnp.int32)
    latest = lax.cummax(jnp.where(gated.segment_start, index, 0))
    counts = counts - (counts - signs)[latest]
    # noise.sample, element by element, on the compressed sequence. Laid out as (K/128, 128)
    # like the dense (n_lines, n_scans): XLA's CPU backend contracts multiply-adds into FMAs
    # differently in a rank-1 loop (the last Horner step of the mean polynomial was left
    # unfused there, 1 ulp off at ~5% of the steps), see the module docstring.
    shape = (size // PAD_MULTIPLE, PAD_MULTIPLE)
    dtype = noise_lib.float_dtype(truth.ranges, truth.incidence)
    r, theta = jnp.broadcast_arrays(
        jnp.asarray(gather(truth.ranges), dtype).reshape(shape),
        jnp.asarray(gather(truth.incidence), dtype).reshape(shape),
    )
    finite = jnp.isfinite(r) & jnp.isfinite(theta)
    r_safe = jnp.where(finite, r, 1.0)
    theta_safe = jnp.where(finite, theta, 0.0)
    z = normal_at(key_normal, noise_index.reshape(shape), dtype)
    measured = (
        r_safe
        + noise_lib.mean(model, r_safe, theta_safe)
        + noise_lib.std(model, r_safe, theta_safe) * z
    )
    measured = measured + counts.reshape(shape).astype(dtype) * jnp.asarray(model.walk_step, dtype)
    valid = noise_lib.valid(model, finite, r_safe, theta_safe, measured)
    measured = jnp.where(valid, measured, jnp.nan)
    # simulate.measure's gate.
    config = scenario.scanner
    inside = (measured >= config.r_min) & (measured <= config.r_max)
    measured = jnp.where(inside, measured, jnp.nan)
    return measured.reshape(size)


@eqx.filter_jit
def identify_gated(
    scenario, gated: GatedSteps, measured: Float[Array, "*batch K"]
) -> Bool[Array, "*batch K"]:
    """`simulate.identify(scenario, simulate.measure(...))[gated.steps]` from the compressed
    measured ranges: Algorithm 3 (`observer.identify`'s rules) on the K entries, with the
    state reset before the entries whose `gated.reset_before` is set.

    A `lax.scan` over the K entries (the batch axes ride along in the carry): at these
    lengths it compiles in well under a second and runs ~20x faster at batch 1024 than
    `observer.identify`'s associative scan, which is built for n ~ 1e5 steps on
    accelerators. The float operations are `observer.identify`'s: |m - last| > delta_max and
    m > r_max in the dtype of `measured`.

    Arguments:
        scenario: the `simulate.Scenario` given to `gate_steps` (only `observer` and
            `n_steps` are used).
        gated: `gate_steps(scenario, truth)`.
        measured: (..., K) `measure_gated` output, m (NaN: missing).
    Returns:
        (..., K) bool: the flags c at `gated.steps` (false at padding).
    """
    _check_gated(scenario, gated, "identify_gated")
    measured = jnp.asarray(measured)
    state = identify_state(measured.shape[:-1], measured.dtype)
    flags, _ = identify_gated_from(scenario.observer, gated.reset_before, measured, state)
    return flags


def identify_state(batch: tuple[int, ...], dtype) -> tuple[Array, Array, Array, Array]:
    """Algorithm 3's state before the first step, for a batch of shape `batch`: (c, last,
    known, far): the flag; the last valid range; whether there is one; whether it was a
    skipped far step (any value above r_max + delta_max, module docstring)."""
    false = jnp.zeros(batch, bool)
    return (false, jnp.zeros(batch, dtype), false, false)


def identify_gated_from(config, reset_before: Bool[Array, " K"], measured, state):
    """Algorithm 3 on compressed measured ranges (..., K) from a given state
    (`identify_state`, or the state a previous call returned): the core of
    `identify_gated`, which a run cut into time segments continues segment by segment.

    Arguments:
        config: the `observer.ObserverConfig` (separation settings).
        reset_before: (K,) `GatedSteps.reset_before`.
        measured: (..., K) m (NaN: missing).
        state: the state before the first entry.
    Returns:
        ((..., K) flags c, the state after the last entry).
    """

    def step(carry, inputs):
        c, last, known, far = carry
        m, reset = inputs
        c = c & ~reset
        known = known | reset
        far = far | reset
        valid = jnp.isfinite(m)
        safe = jnp.where(valid, m, 0.0)
        toggle = jnp.zeros_like(valid)
        if config.difference_assumption:
            toggle = valid & known & (far | (jnp.abs(safe - last) > config.delta_max))
        c = c ^ toggle
        if config.range_assumption:
            c = c & ~(valid & (safe > config.r_max))
        last = jnp.where(valid, safe, last)
        known = known | valid
        far = far & ~valid
        return (c, last, known, far), c & valid

    measured = jnp.asarray(measured)
    batch = measured.shape[:-1]
    inputs = (jnp.moveaxis(measured, -1, 0), reset_before.reshape((-1,) + (1,) * len(batch)))
    state, flags = jax.lax.scan(step, state, inputs)
    return jnp.moveaxis(flags, 0, -1), state


# --------------------------------------------------------------------------- update inputs
# The observer's inputs at the gated update steps, for the batch-last engines (`simulate`'s
# batch-last path, `jaxscan.segmented`): what `observer.gather_inputs` gathers from the dense
# (n,) arrays, read from the gated ones.


def update_inputs(scenario, truth, gated, measured, is_target, max_updates: int):
    """`observer.gather_inputs` of one member from its gated measured ranges and flags (K,)
    (`measure_gated`, `identify_gated`), without the (n,) arrays: a step off the gated
    set is never the target. Returns (UpdateInputs with leading axis max_updates, count)."""
    positions, count = update_positions(is_target, max_updates)
    active = jnp.arange(max_updates) < count
    return update_inputs_at(scenario, truth, gated, measured, is_target, positions, active), count


def dense_flags(gated: GatedSteps, is_target: Bool[Array, " K"]) -> Bool[Array, " n"]:
    """One member's target flags (n,) at every step from its gated flags (K,)
    (`identify_gated`): false off the gated set, where a step is never the target."""
    flags = jnp.zeros((gated.n_steps + 1,), bool)  # padding entries hold step n
    return flags.at[gated.steps].set(is_target)[: gated.n_steps]


def dense_returned(gated: GatedSteps, measured: Float[Array, " K"]) -> Bool[Array, " n"]:
    """Which of the n steps returned a range, from one member's gated measured ranges (K,):
    at the gated steps a finite measurement, off them the certainly-far steps
    (`GatedSteps.far`; the others off the set are certainly missing)."""
    if gated.far is None:
        raise ValueError("dense_returned: these GatedSteps have no `far` mask (gate_steps's)")
    returned = jnp.concatenate([gated.far, jnp.zeros((1,), bool)])  # padding holds step n
    return returned.at[gated.steps].set(jnp.isfinite(measured))[: gated.n_steps]


def update_positions(is_update, max_updates: int):
    """The gated positions (max_updates,) int of the update entries, in order (padding 0),
    and their number, of one member's update flags `is_update` (K,) on the gated entries."""
    (positions,) = jnp.nonzero(is_update, size=max_updates, fill_value=0)
    return positions, jnp.sum(is_update)


def update_inputs_at(scenario, truth, gated, measured, is_target, positions, active, first_step=0):
    """The UpdateInputs (m,) of one member's updates at gated `positions` (m,), `active`
    (m,) marking the real ones (`update_inputs`); `truth` the `scenario.GroundTruth`
    and `gated` the `GatedSteps` of the run, `measured` and `is_target` (K,) its gated values.

    For a window of the run (`jaxscan.segmented`): `truth` and `gated` are the window's,
    whose local step 0 is the global step `first_step`; `UpdateInputs.step` holds global
    steps."""
    update_steps = jnp.where(active, gated.steps[positions], 0).astype(jnp.int32)
    n_scans = scenario.observer.n_scans
    index = update_steps[:, None] - jnp.array([0, 1, n_scans, n_scans + 1], jnp.int32)
    safe_index = jnp.maximum(index, 0)
    view = (index >= 0) & truth.in_view[safe_index]
    position = gated.position[safe_index]
    safe_position = jnp.maximum(position, 0)
    target = view & (position >= 0) & is_target[safe_position]
    return obs.UpdateInputs(
        step=jnp.where(active, update_steps + first_step, 0).astype(jnp.int32),
        active=active,
        origins=truth.origins[safe_index],
        directions=truth.directions[safe_index],
        measured=jnp.where(target, measured[safe_position], jnp.nan),
        in_view=view,
    )
