"""jaxscan.lie against scipy's Rotation/Slerp, group identities, gradients, shapes, dtypes."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation, Slerp

from jaxscan import lie

# Jitted once per shape and reused across tests: eager dispatch would compile op by op.
L = SimpleNamespace(**{name: jax.jit(getattr(lie, name)) for name in lie.__all__})
N = 300
HYP = settings(max_examples=60, deadline=None)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    """Unnormalised random quaternions (w, x, y, z) with norms between ~0.5 and ~3."""
    q = rng.normal(size=(n, 4))
    return q * rng.uniform(0.5, 3.0, size=(n, 1)) / np.linalg.norm(q, axis=-1, keepdims=True)


def random_rotvecs(rng: np.random.Generator, n: int, max_angle: float = np.pi) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * rng.uniform(0.0, max_angle, size=(n, 1))


def scipy_rot(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.array(q), scalar_first=True)


def same_rotation(qa, qb, atol=1e-12):
    """Quaternions equal up to the double cover sign."""
    qa, qb = np.asarray(qa), np.asarray(qb)
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    qb = qb / np.linalg.norm(qb, axis=-1, keepdims=True)
    dot = np.abs(np.sum(qa * qb, axis=-1))
    np.testing.assert_allclose(dot, 1.0, atol=atol)


# ----------------------------------------------------------------- scipy references


def test_quat_to_matrix_matches_scipy(rng):
    q = random_quats(rng, N)
    np.testing.assert_allclose(L.quat_to_matrix(q), scipy_rot(q).as_matrix(), atol=1e-14)


def test_matrix_to_quat_matches_scipy_canonical(rng):
    R = scipy_rot(random_quats(rng, N)).as_matrix()
    q = np.asarray(L.matrix_to_quat(R))
    assert np.all(q[:, 0] >= 0)
    ref = Rotation.from_matrix(R).as_quat(canonical=True, scalar_first=True)
    np.testing.assert_allclose(q, ref, atol=1e-14)


def test_matrix_quat_rotvec_round_trips(rng):
    q = random_quats(rng, N)
    unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    canonical = unit * np.sign(unit[:, :1])
    np.testing.assert_allclose(L.matrix_to_quat(L.quat_to_matrix(q)), canonical, atol=1e-14)
    rv = np.array(L.quat_to_rotvec(q))
    np.testing.assert_allclose(rv, scipy_rot(q).as_rotvec(), atol=1e-13)
    assert np.all(np.linalg.norm(rv, axis=-1) <= np.pi + 1e-12)
    same_rotation(L.rotvec_to_quat(rv), q)
    np.testing.assert_allclose(
        L.rotvec_to_quat(rv),
        Rotation.from_rotvec(rv).as_quat(scalar_first=True, canonical=True),
        atol=1e-14,
    )


def test_so3_exp_log_match_scipy(rng):
    w = random_rotvecs(rng, N, max_angle=3.1)
    R = np.asarray(L.so3_exp(w))
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(L.so3_log(R), w, atol=1e-12)
    # Beyond pi the log wraps to the equivalent vector of angle 2 pi - |w|, as scipy does.
    big = random_rotvecs(rng, N, max_angle=12.0)
    np.testing.assert_allclose(
        L.so3_log(L.so3_exp(big)), Rotation.from_rotvec(big).as_rotvec(), atol=1e-11
    )


def test_composition_quaternion_matrix_scipy(rng):
    q1, q2 = random_quats(rng, N), random_quats(rng, N)
    q12 = L.quat_multiply(q1, q2)
    np.testing.assert_allclose(np.linalg.norm(q12, axis=-1), 1.0, atol=1e-14)
    R12 = np.einsum("nij,njk->nik", L.quat_to_matrix(q1), L.quat_to_matrix(q2))
    np.testing.assert_allclose(L.quat_to_matrix(q12), R12, atol=1e-14)
    same_rotation(q12, (scipy_rot(q1) * scipy_rot(q2)).as_quat(scalar_first=True))


def test_quat_rotate_matches_matrix_and_scipy(rng):
    q = random_quats(rng, N)
    p = rng.normal(size=(N, 3))
    out = L.quat_rotate(q, p)
    np.testing.assert_allclose(out, np.einsum("nij,nj->ni", L.quat_to_matrix(q), p), atol=1e-14)
    np.testing.assert_allclose(out, scipy_rot(q).apply(p), atol=1e-13)


def test_quat_rotate_is_eq_2_24(rng):
    """q (0, p) q^-1 spelled out with the Hamilton product."""
    q = random_quats(rng, 20)
    p = rng.normal(size=(20, 3))
    unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    pure = np.concatenate([np.zeros((20, 1)), p], axis=-1)
    # Products of unnormalised inputs would be renormalised, so undo that on the pure quaternion.
    conj = L.quat_multiply(L.quat_multiply(unit, pure), L.quat_conjugate(unit))
    scaled = np.asarray(conj) * np.linalg.norm(p, axis=-1, keepdims=True)
    np.testing.assert_allclose(scaled[:, 0], 0.0, atol=1e-13)
    np.testing.assert_allclose(scaled[:, 1:], L.quat_rotate(q, p), atol=1e-13)


def test_quat_conjugate_is_inverse(rng):
    q = random_quats(rng, N)
    ident = L.quat_multiply(q, L.quat_conjugate(q))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (N, 1)), atol=1e-14)


def test_axis_angle_to_quat_normalises_axis(rng):
    axis = rng.normal(size=(N, 3)) * 5.0
    angle = rng.uniform(-4.0, 4.0, size=N)
    unit = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    q = np.asarray(L.axis_angle_to_quat(axis, angle))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(q[:, 0], np.cos(angle / 2), atol=1e-14)
    same_rotation(q, Rotation.from_rotvec(unit * angle[:, None]).as_quat(scalar_first=True))


def test_slerp_matches_scipy(rng):
    n_pairs = 60
    q0, q1 = random_quats(rng, n_pairs), random_quats(rng, n_pairs)
    # Half of the pairs have q0.q1 < 0: eq. 4.2 as printed would take the long arc there.
    assert 10 < np.sum(np.sum(q0 * q1, axis=-1) < 0) < n_pairs - 10
    t = np.array([0.0, 0.1, 0.25, 0.5, 0.77, 0.9, 1.0])
    out = np.asarray(L.slerp(q0[:, None], q1[:, None], t))  # (pairs, t, 4)
    for i in range(n_pairs):
        ref = Slerp([0.0, 1.0], scipy_rot(np.stack([q0[i], q1[i]])))(t)
        np.testing.assert_allclose(
            L.quat_to_matrix(out[i]), ref.as_matrix(), atol=1e-13, err_msg=f"pair {i}"
        )
    same_rotation(out[:, 0], q0)
    same_rotation(out[:, -1], q1)


def test_slerp_takes_the_shorter_arc():
    q0 = np.array([1.0, 0, 0, 0])
    q1 = np.array([np.cos(1.0), 0, np.sin(1.0), 0])  # 2 rad about y
    mid = L.slerp(q0, -q1, 0.5)  # same rotation, opposite hemisphere
    np.testing.assert_allclose(L.quat_to_rotvec(mid), [0.0, 1.0, 0.0], atol=1e-14)


SLERP_GRAD = jax.jit(
    jax.grad(lambda a, b, t: jnp.sum(lie.slerp(a, b, t) * jnp.arange(1.0, 5.0)), argnums=(0, 1, 2))
)


def test_slerp_stable_when_endpoints_coincide():
    q = jnp.asarray(L.quat_normalize(jnp.array([0.3, -0.2, 0.9, 0.1])))
    for q1 in (q, q + 1e-9 * jnp.array([0.0, 1.0, 0.0, 0.0])):
        out = L.slerp(q, q1, jnp.array([0.0, 0.3, 1.0]))
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(out, np.tile(q, (3, 1)), atol=1e-8)
    grads = SLERP_GRAD(q, q, 0.3)
    assert all(np.all(np.isfinite(g)) for g in grads)


# ----------------------------------------------------------------- hat / vee / se3


def test_hat_vee(rng):
    a, b = rng.normal(size=(N, 3)), rng.normal(size=(N, 3))
    H = np.asarray(L.hat(a))
    np.testing.assert_allclose(H, -np.swapaxes(H, -1, -2))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", H, b), np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(L.vee(H), a)
    xi = rng.normal(size=(N, 6))
    X = np.asarray(L.se3_hat(xi))
    np.testing.assert_array_equal(X[:, 3], 0.0)
    np.testing.assert_allclose(L.se3_vee(X), xi)


def test_small_matmul_is_matmul_with_broadcast_batches(rng):
    a = rng.normal(size=(5, 1, 4, 4))
    b = rng.normal(size=(3, 4, 2))
    np.testing.assert_allclose(L.small_matmul(a, b), np.matmul(a, b), rtol=1e-13, atol=1e-14)
    assert L.small_matmul(a.astype(np.float32), b.astype(np.float32)).dtype == jnp.float32


def test_se3_exp_matches_matrix_exponential(rng):
    xi = np.concatenate([random_rotvecs(rng, 20, 3.0), rng.normal(size=(20, 3))], axis=-1)
    xi[0, :3] = 0.0
    xi[1, :3] = 1e-5  # Taylor branch of V
    out = np.asarray(L.se3_exp(xi))
    for i in range(len(xi)):
        ref = scipy.linalg.expm(np.asarray(L.se3_hat(xi[i])))
        np.testing.assert_allclose(out[i], ref, atol=1e-13)


def test_pose_helpers(rng):
    R = Rotation.random(N, random_state=1).as_matrix()
    p = rng.normal(size=(N, 3))
    X = L.make_pose(R, p)
    x = rng.normal(size=(N, 3))
    np.testing.assert_allclose(L.transform_points(X, x), np.einsum("nij,nj->ni", R, x) + p)
    Xi = L.pose_inverse(X)
    np.testing.assert_allclose(Xi @ X, np.broadcast_to(np.eye(4), (N, 4, 4)), atol=1e-14)
    np.testing.assert_allclose(L.transform_points(Xi, L.transform_points(X, x)), x, atol=1e-13)


# ----------------------------------------------------------------- group identities

quats8 = hnp.arrays(np.float64, (8, 4), elements=st.floats(-1.0, 1.0))
rotvecs8 = hnp.arrays(np.float64, (8, 3), elements=st.floats(-10.0, 10.0))
twists8 = hnp.arrays(np.float64, (8, 6), elements=st.floats(-5.0, 5.0))

so3_exp = jax.jit(lie.so3_exp)
so3_log = jax.jit(lie.so3_log)
se3_exp = jax.jit(lie.se3_exp)
se3_log = jax.jit(lie.se3_log)
quat_to_matrix = jax.jit(lie.quat_to_matrix)
quat_multiply = jax.jit(lie.quat_multiply)
quat_conjugate = jax.jit(lie.quat_conjugate)
pose_inverse = jax.jit(lie.pose_inverse)
EYE3 = np.eye(3)


def assert_rotation(R):
    R = np.asarray(R)
    np.testing.assert_allclose(
        np.swapaxes(R, -1, -2) @ R, np.broadcast_to(EYE3, R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@HYP
@given(quats8)
def test_exp_of_log_is_identity(q):
    assume(np.all(np.linalg.norm(q, axis=-1) > 1e-3))
    R = quat_to_matrix(q)
    np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-12)
    assert np.all(np.linalg.norm(so3_log(R), axis=-1) <= np.pi + 1e-12)


@HYP
@given(rotvecs8)
def test_exp_is_a_rotation(w):
    assert_rotation(so3_exp(w))


@HYP
@given(rotvecs8, rotvecs8)
def test_closure_and_inverse(w1, w2):
    R1, R2 = np.asarray(so3_exp(w1)), np.asarray(so3_exp(w2))
    R12 = R1 @ R2
    assert_rotation(R12)
    np.testing.assert_allclose(so3_exp(so3_log(R12)), R12, atol=1e-12)
    np.testing.assert_allclose(so3_exp(-w1) @ R1, np.broadcast_to(EYE3, R1.shape), atol=1e-12)


@HYP
@given(quats8, quats8)
def test_quaternion_group(q1, q2):
    assume(
        np.all(np.linalg.norm(q1, axis=-1) > 1e-3) and np.all(np.linalg.norm(q2, axis=-1) > 1e-3)
    )
    np.testing.assert_allclose(
        quat_to_matrix(quat_multiply(q1, q2)), quat_to_matrix(q1) @ quat_to_matrix(q2), atol=1e-12
    )
    np.testing.assert_allclose(  # associativity
        quat_multiply(quat_multiply(q1, q2), q1),
        quat_multiply(q1, quat_multiply(q2, q1)),
        atol=1e-12,
    )
    ident = np.asarray(quat_multiply(quat_conjugate(q1), q1))
    np.testing.assert_allclose(ident, np.broadcast_to([1.0, 0, 0, 0], (8, 4)), atol=1e-12)


@HYP
@given(twists8)
def test_se3_exp_log_round_trip(xi):
    angle = np.linalg.norm(xi[:, :3], axis=-1)
    assume(np.all(angle < np.pi - 1e-3))
    X = se3_exp(xi)
    np.testing.assert_allclose(se3_log(X), xi, atol=1e-10)
    np.testing.assert_allclose(
        pose_inverse(X) @ X, np.broadcast_to(np.eye(4), (8, 4, 4)), atol=1e-12
    )


@HYP
@given(twists8, rotvecs8)
def test_se3_log_exp_round_trip(xi, w):
    X = np.asarray(se3_exp(xi))
    np.testing.assert_allclose(se3_exp(se3_log(X)), X, atol=1e-10)


# ----------------------------------------------------------------- gradients


def central_jacobian(f, x, h=1e-6):
    """Central differences of f at x, all 2 x.size perturbations in one batched call."""
    x = np.asarray(x, dtype=np.float64)
    E = h * np.eye(x.size).reshape(x.size, *x.shape)
    out = np.asarray(f(np.concatenate([x + E, x - E])))
    diff = (out[: x.size] - out[x.size :]) / (2 * h)  # (x.size, *f_shape)
    return np.moveaxis(diff, 0, -1).reshape(out.shape[1:] + x.shape)


AXIS = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
GRAD_POINTS = {
    "zero": np.zeros(3),
    "tiny": 1e-7 * AXIS,
    "moderate": 0.7 * AXIS,
    "near_pi": (np.pi - 1e-3) * AXIS,
}


def _log_of_exp(w):
    return lie.so3_log(lie.so3_exp(w))


def _se3_log_of_exp(xi):
    return lie.se3_log(lie.se3_exp(xi))


JAC = {
    (name, mode): jax.jit(jac(fn))
    for name, fn in [
        ("so3_exp", lie.so3_exp),
        ("so3_log", lie.so3_log),
        ("log_of_exp", _log_of_exp),
        ("se3_exp", lie.se3_exp),
        ("se3_log_of_exp", _se3_log_of_exp),
    ]
    for mode, jac in [("rev", jax.jacrev), ("fwd", jax.jacfwd)]
}


@pytest.mark.parametrize("mode", ["rev", "fwd"])
@pytest.mark.parametrize("where", list(GRAD_POINTS))
def test_so3_exp_gradient(where, mode):
    w = GRAD_POINTS[where]
    J = np.asarray(JAC["so3_exp", mode](w))
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J, central_jacobian(L.so3_exp, w), atol=1e-8)
    if where == "zero":
        np.testing.assert_allclose(np.moveaxis(J, -1, 0), L.hat(np.eye(3)), atol=1e-14)


# Reverse mode is where a NaN from an unused branch would surface; forward mode is cheaper to
# compile and checked for so3_exp only.
@pytest.mark.parametrize("mode", ["rev"])
@pytest.mark.parametrize("where", list(GRAD_POINTS))
def test_so3_log_gradient(where, mode):
    w = GRAD_POINTS[where]
    R = np.asarray(L.so3_exp(w))
    # Off-manifold matrix perturbations: the log's own Jacobian in all 9 entries.
    J = np.asarray(JAC["so3_log", mode](R))
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J, central_jacobian(L.so3_log, R), atol=1e-7)
    # On the manifold, log(exp(w)) = w for |w| < pi: the Jacobian is the identity.
    np.testing.assert_allclose(JAC["log_of_exp", mode](w), EYE3, atol=1e-8)


@pytest.mark.parametrize("where", ["zero", "near_pi"])
def test_se3_gradients(where):
    xi = np.concatenate([GRAD_POINTS[where], [0.1, -0.2, 0.3]])
    J = np.asarray(JAC["se3_exp", "rev"](xi))
    np.testing.assert_allclose(J, central_jacobian(L.se3_exp, xi), atol=1e-8)
    np.testing.assert_allclose(JAC["se3_log_of_exp", "rev"](xi), np.eye(6), atol=1e-8)


# ----------------------------------------------------------------- shapes, dtypes, jit


def shape_of(fn, *args):
    """Output shape by tracing only (no compilation)."""
    return jax.eval_shape(fn, *args).shape


@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2)])
def test_batch_shapes(batch, rng):
    q = random_quats(rng, int(np.prod(batch, dtype=int))).reshape(*batch, 4)
    w = rng.normal(size=(*batch, 3))
    xi = rng.normal(size=(*batch, 6))
    R = Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(*batch, 3, 3)
    X = np.asarray(L.se3_exp(xi))
    q_other = np.array([0.5, 0.5, -0.5, 0.5])
    cases = [
        (lie.hat, (w,), (3, 3)),
        (lie.vee, (R,), (3,)),
        (lie.se3_hat, (xi,), (4, 4)),
        (lie.se3_vee, (X,), (6,)),
        (lie.so3_exp, (w,), (3, 3)),
        (lie.so3_log, (R,), (3,)),
        (lie.se3_exp, (xi,), (4, 4)),
        (lie.se3_log, (X,), (6,)),
        (lie.quat_normalize, (q,), (4,)),
        (lie.quat_to_matrix, (q,), (3, 3)),
        (lie.matrix_to_quat, (R,), (4,)),
        (lie.quat_to_rotvec, (q,), (3,)),
        (lie.rotvec_to_quat, (w,), (4,)),
        (lie.quat_conjugate, (q,), (4,)),
        # Broadcasting against an unbatched partner, on either side.
        (lie.quat_multiply, (q, q_other), (4,)),
        (lie.quat_multiply, (q_other, q), (4,)),
        (lie.quat_rotate, (q, np.ones(3)), (3,)),
        (lie.quat_rotate, (q_other, w), (3,)),
        (lie.slerp, (q, q_other, 0.5), (4,)),
        (lie.slerp, (q_other, q_other, np.zeros(batch)), (4,)),
        (lie.axis_angle_to_quat, (np.ones(3), np.zeros(batch)), (4,)),
        (lie.axis_angle_to_quat, (w, 0.3), (4,)),
        (lie.make_pose, (R, np.zeros(3)), (4, 4)),
        (lie.make_pose, (np.eye(3), w), (4, 4)),
        (lie.pose_inverse, (X,), (4, 4)),
        (lie.transform_points, (X, np.ones(3)), (3,)),
        (lie.transform_points, (np.eye(4), w), (3,)),
    ]
    for fn, args, tail in cases:
        assert shape_of(fn, *args) == (*batch, *tail), fn.__name__
    # Values, not just shapes, at this batch shape.
    np.testing.assert_allclose(L.so3_exp(w), R, atol=1e-14)
    np.testing.assert_allclose(
        L.quat_rotate(q_other, w), w @ np.asarray(L.quat_to_matrix(q_other)).T, atol=1e-14
    )


def test_broadcast_across_batches(rng):
    q = random_quats(rng, 6).reshape(3, 1, 2, 4)
    p = rng.normal(size=(5, 1, 3))
    out = L.quat_rotate(q, p[None])
    assert out.shape == (3, 5, 2, 3)
    ref = np.einsum("abij,cj->acbi", L.quat_to_matrix(q[:, 0]), p[:, 0])
    np.testing.assert_allclose(out, ref, atol=1e-14)
    t = np.linspace(0, 1, 2)
    slerped = L.slerp(q, q[0, 0, 0], t)
    assert slerped.shape == (3, 1, 2, 4)
    same_rotation(slerped[0, 0, 1], q[0, 0, 0])


FLOAT32_CASES = {
    "hat": (lie.hat, [(3,)]),
    "vee": (lie.vee, [(3, 3)]),
    "so3_exp": (lie.so3_exp, [(3,)]),
    "so3_log": (lie.so3_log, [(3, 3)]),
    "se3_exp": (lie.se3_exp, [(6,)]),
    "se3_log": (lie.se3_log, [(4, 4)]),
    "quat_rotate": (lie.quat_rotate, [(4,), (3,)]),
    "quat_multiply": (lie.quat_multiply, [(4,), (4,)]),
    "quat_to_rotvec": (lie.quat_to_rotvec, [(4,)]),
    "matrix_to_quat": (lie.matrix_to_quat, [(3, 3)]),
    "slerp": (lambda a, b: lie.slerp(a, b, np.float32(0.3)), [(4,), (4,)]),
    "axis_angle_to_quat": (lambda a: lie.axis_angle_to_quat(a, np.float32(0.3)), [(3,)]),
    "make_pose": (lie.make_pose, [(3, 3), (3,)]),
    "pose_inverse": (lie.pose_inverse, [(4, 4)]),
    "transform_points": (lie.transform_points, [(4, 4), (3,)]),
}


@pytest.mark.parametrize("name", list(FLOAT32_CASES))
def test_float32_preserved(name):
    fn, shapes = FLOAT32_CASES[name]
    args = [jax.ShapeDtypeStruct((2, *s), jnp.float32) for s in shapes]
    assert jax.eval_shape(fn, *args).dtype == jnp.float32


def test_float32_values_close_to_float64(rng):
    xi = rng.normal(size=(50, 6))
    out32 = L.se3_log(L.se3_exp(xi.astype(np.float32)))
    assert out32.dtype == jnp.float32
    np.testing.assert_allclose(out32, L.se3_log(L.se3_exp(xi)), atol=2e-5)
    q = random_quats(rng, 50).astype(np.float32)
    np.testing.assert_allclose(
        L.slerp(q, q[::-1], 0.3), L.slerp(q.astype(np.float64), q[::-1], 0.3), atol=1e-5
    )


def test_jit_and_vmap_agree(rng):
    xi = rng.normal(size=(7, 6))
    direct = L.se3_exp(xi)
    np.testing.assert_allclose(jax.jit(jax.vmap(lie.se3_exp))(xi), direct, atol=1e-14)
    q = random_quats(rng, 7)
    vmapped = jax.jit(jax.vmap(lie.slerp, in_axes=(0, None, None)))(q, q[0], 0.4)
    np.testing.assert_allclose(vmapped, L.slerp(q, q[0], 0.4), atol=1e-14)


@pytest.mark.parametrize(
    "fn, arg",
    [
        (lie.hat, np.zeros(4)),
        (lie.vee, np.zeros((3, 4))),
        (lie.se3_exp, np.zeros(3)),
        (lie.quat_normalize, np.zeros(3)),
        (lie.matrix_to_quat, np.zeros((4, 4))),
    ],
)
def test_bad_shapes_raise(fn, arg):
    with pytest.raises(ValueError, match="shape"):
        fn(arg)
