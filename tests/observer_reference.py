"""An independent float64 NumPy reference of the thesis observer: Algorithm 1 as a plain loop
over every time step, with scipy's matrix exponential and a NumPy Möller-Trumbore.

It implements section 4.1.5 with the decisions of THESIS-NOTES literally, step by step (one
closed-form exp(dt T) per step, predictions for every in-view step, Algorithm 3
sequentially), and shares no code with `jaxscan.observer` or `jaxscan.thesis`. The tests
compare the two; the simulation benchmark uses it as the thesis-style baseline.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def _so3_exp(w):
    """Rodrigues (eq. 2.19); scipy's expm for tiny angles."""
    theta = np.linalg.norm(w)
    if theta < 1e-6:
        return expm(_hat(w))
    K = _hat(w / theta)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _se3_exp(xi):
    """Closed-form SE(3) exponential (the V matrix); scipy's expm for tiny angles."""
    w, v = xi[:3], xi[3:]
    theta = np.linalg.norm(w)
    out = np.eye(4)
    if theta < 1e-6:
        matrix = np.zeros((4, 4))
        matrix[:3, :3] = _hat(w)
        matrix[:3, 3] = v
        return expm(matrix)
    K = _hat(w / theta)
    out[:3, :3] = np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K
    V = np.eye(3) + (1 - np.cos(theta)) / theta * K + (theta - np.sin(theta)) / theta * K @ K
    out[:3, 3] = V @ v
    return out


def cast(origin, direction, vertices, triangles, eps=1e-12):
    """Nearest hit range of one ray (NaN on a miss), ties to the lowest index."""
    v0 = vertices[triangles[:, 0]]
    e1 = vertices[triangles[:, 1]] - v0
    e2 = vertices[triangles[:, 2]] - v0
    b = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, b)
    ok = np.abs(det) > eps
    det_safe = np.where(ok, det, 1.0)
    a = origin - v0
    alpha = np.einsum("ij,ij->i", a, b) / det_safe
    q = np.cross(a, e1)
    beta = q @ direction / det_safe
    s = np.einsum("ij,ij->i", e2, q) / det_safe
    hit = ok & (alpha >= 0) & (beta >= 0) & (alpha + beta <= 1) & (s > eps)
    if not hit.any():
        return np.nan
    return float(np.min(np.where(hit, s, np.inf)))


def identify(measured, difference=True, range_rule=True, delta_max=0.1, r_max=1.0):
    """Algorithm 3, sequentially."""
    flags = np.zeros(len(measured), bool)
    c = False
    last = None
    for i, r in enumerate(measured):
        if not np.isfinite(r):
            continue
        if difference and last is not None and abs(r - last) > delta_max:
            c = not c
        if range_rule and r > r_max:
            c = False
        last = r
        flags[i] = c
    return flags


def _first_three(points, present):
    chosen = [points[i] for i in range(4) if present[i]][:3]
    return chosen


def _normal(points, present):
    p1, p2, p3 = _first_three(points, present)
    n = np.cross(p2 - p1, p3 - p1)
    norm = np.linalg.norm(n)
    return n / norm if norm > 0 else n


def run(
    origins,
    directions,
    in_view,
    measured,
    S0,
    T0,
    W0,
    size0,
    unit_vertices,
    triangles,
    gains,
    *,
    dt,
    n_scans,
    predictions="current",
    quarter_pi_rule=True,
    size_signs=(1.0, -1.0),
    delta_max=0.1,
    r_max=1.0,
):
    """Run the observer over every step; returns (poses (n+1,4,4), sizes (n+1,), flags).

    `gains` is a dict with keys R, omega, alpha, p, v, a, s. Element k of the outputs is the
    estimate X[k] (element 0 the initial estimate).
    """
    n = len(measured)
    flags = identify(measured, delta_max=delta_max, r_max=r_max)
    S, T, W, size = S0.copy(), T0.copy(), W0.copy(), float(size0)
    poses, sizes = [S.copy()], [size]
    stored = np.full(n, np.nan)

    def predict(S_est, size_est, k):
        R, p = S_est[:3, :3], S_est[:3, 3]
        o = R.T @ (origins[k] - p)
        d = R.T @ directions[k]
        return cast(o, d, size_est * unit_vertices, triangles)

    for ii in range(n):
        if in_view[ii]:
            stored[ii] = predict(S, size, ii)
        S_next = S @ _se3_exp(dt * T)
        T_next = T + dt * W
        W_next = W.copy()
        size_next = size
        if flags[ii]:
            u = [ii, ii - 1, ii - n_scans, ii - 1 - n_scans]
            exists = [k >= 0 and bool(in_view[k]) for k in u]
            meas = np.array(
                [measured[k] if exists[j] and flags[k] else np.nan for j, k in enumerate(u)]
            )
            if predictions == "current":
                pred = np.array(
                    [predict(S, size, k) if exists[j] else np.nan for j, k in enumerate(u)]
                )
            else:
                pred = np.array([stored[k] if exists[j] else np.nan for j, k in enumerate(u)])
            o = np.array([origins[max(k, 0)] for k in u])
            d = np.array([directions[max(k, 0)] for k in u])
            mp, pp = np.isfinite(meas), np.isfinite(pred)
            P_meas = o + d * np.where(mp, meas, 0)[:, None]
            P_pred = o + d * np.where(pp, pred, 0)[:, None]
            r_update = np.zeros(3)
            if mp.sum() >= 3 and pp.sum() >= 3:
                n_pred = _normal(P_pred, pp)
                n_meas = _normal(P_meas, mp)
                if n_pred @ n_meas < 0:
                    n_meas = -n_meas
                axis = np.cross(n_pred, n_meas)
                psi = np.arctan2(np.linalg.norm(axis), abs(n_pred @ n_meas))
                sign = 1.0 if (psi <= np.pi / 4 or not quarter_pi_rule) else -1.0
                r_update = sign * axis
            p_update = np.zeros(3)
            position_ok = mp.sum() >= 1 and pp.sum() >= 1 and exists[0] and exists[1] and exists[3]
            if position_ok:
                mean_meas = P_meas[mp].mean(0)
                mean_pred = P_pred[pp].mean(0)
                mu_r = np.concatenate([meas[mp], pred[pp]]).mean()
                p0 = o[0]
                p1, p2, p3 = p0 + mu_r * d[0], p0 + mu_r * d[1], p0 + mu_r * d[3]
                spacing = np.array(
                    [np.linalg.norm(p1 - p0), np.linalg.norm(p2 - p1), np.linalg.norm(p3 - p2)]
                )
                scale = np.where(spacing > 1e-9, 1.0 / np.where(spacing > 1e-9, spacing, 1), 0)
                p_update = scale * (mean_meas - mean_pred)
            s_update = 0.0
            if mp.sum() >= 1 and pp.sum() >= 1:
                if np.array_equal(mp, pp):
                    s_update = size_signs[1] * (meas[mp].mean() - pred[pp].mean())
                else:
                    s_update = size_signs[0] * (p_update @ d[0])
            R_next = S_next[:3, :3]
            r_body = R_next.T @ r_update
            p_body = R_next.T @ p_update
            S_new = S_next.copy()
            S_new[:3, :3] = _so3_exp(gains["R"] * r_update) @ R_next
            S_new[:3, 3] = S_next[:3, 3] + gains["p"] * p_update
            T_next = T_next + np.concatenate([gains["omega"] * r_body, gains["v"] * p_body])
            W_next = W_next + np.concatenate([gains["alpha"] * r_body, gains["a"] * p_body])
            S_next = S_new
            size_next = size + gains["s"] * s_update
        S, T, W, size = S_next, T_next, W_next, size_next
        poses.append(S.copy())
        sizes.append(size)
    return np.array(poses), np.array(sizes), flags
