"""The thesis's claims (THESIS-NOTES "Results (4.2)") and how each is decided.

Every claim names the cases it reads (experiments/configs), a criterion stated in words, and
a function that applies it to the cases' numbers. A claim whose cases are missing is
undecided (`holds: null`); one that fails is reported as failing, with the numbers.

Criteria, on the absolute error e(t) of one quantity (orientation modulo the target's
symmetries, deg; position, mm; size, % of the true size), e0 = |e(0)|, T the run's duration:

- converges: final |e| <= 10% of e0 and the settling time is finite (|e| stays within 5% of
  e0 from some time to the end of the run: the "time to within 5%" of 4.2.6).
- bounded: max |e| over the second half of the run (t >= T/2) <= e0 (stable, no divergence).
- tracks: bounded, and mean |e| over the second half < 50% of e0.
- lags: mean |e| over the second half > 5% of e0 (an error that persists outside the 5% band).
- rebound: max over t of (|e(t)| - min over s <= t of |e(s)|): how far the error climbs back
  above its lowest value so far (0 for a monotone decay).

For a rotating target, the orientation error also has a sign: phi(t), the component along the
target's rotation axis of the error rotation (estimate relative to truth, in the body frame,
after the symmetry that minimises it), positive when the estimate is *ahead* of the rotation:

- overshoot: max of phi(t) after phi first reaches <= 0: how far the estimate runs ahead of
  the rotating target once it has caught up with it (0 if it never does; "more overshoot"
  compares it between the twist and the screw path);
- trails: mean phi over the second half < -5% of e0 (the estimate lags behind the rotation).

This module is plain Python and NumPy: it reads the `stats` that experiments.reproduce
computes from each case's history (see `series_stats`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

CONVERGES = (
    "converges: final |e| <= 10% of the initial |e0| and settling time (within 5% of |e0| "
    "to the end of the run) finite"
)
BOUNDED = "bounded: max |e| over the second half of the run <= |e0|"
TRACKS = "tracks: bounded and mean |e| over the second half < 50% of |e0|"
REBOUND = "rebound: max over t of |e(t)| - min_{s<=t} |e(s)| (0 for a monotone decay)"
OVERSHOOT = (
    "overshoot: max of phi(t) after phi first reaches <= 0, phi the signed orientation error "
    "along the target's rotation axis (positive: the estimate ahead of the rotating target)"
)
TRAILS = "trails: mean phi over the second half < -5% of |e0| (the estimate lags the rotation)"

QUANTITIES = {"orientation": "deg", "position": "mm", "size": "%"}


def series_stats(
    times, errors, *, final: float, settling: float | None, signed=None
) -> dict[str, Any]:
    """Numbers of one error series that the criteria read.

    Arguments:
        times: (m,) s, increasing; errors: (m,) absolute errors in display units (deg, mm, %).
        final: |error| at the end of the run (the summary's, same units).
        settling: settling time, s (None: never).
        signed: (m,) optional signed error phi (orientation of a rotating target, deg).
    Returns:
        dict: initial, final, settling_s, peak, late_max, late_mean, late_median (over
        t >= T/2), late_variation_per_s (total variation over the second half / its length),
        rebound; with `signed`: overshoot (max phi after phi first reaches <= 0, else 0) and
        late_signed_mean (mean phi over the second half).
    """
    times = np.asarray(times, float)
    errors = np.abs(np.asarray(errors, float))
    valid = np.isfinite(errors)
    signed = None if signed is None else np.asarray(signed, float)[valid]
    times, errors = times[valid], errors[valid]
    if errors.size == 0:
        return {"initial": math.nan, "final": abs(final), "settling_s": settling}
    late = times >= 0.5 * times[-1]
    late_errors = errors[late]
    span = max(times[late][-1] - times[late][0], 1e-12)
    extra = {}
    if signed is not None and np.all(np.isfinite(signed)):
        behind = np.nonzero(signed <= 0)[0]
        after = signed[behind[0] :] if behind.size else np.zeros(1)
        extra = {
            "overshoot": float(max(after.max(), 0.0)),
            "late_signed_mean": float(signed[late].mean()),
        }
    return {
        "initial": float(errors[0]),
        "final": float(abs(final)),
        "settling_s": settling,
        "peak": float(errors.max()),
        "late_max": float(late_errors.max()),
        "late_mean": float(late_errors.mean()),
        "late_median": float(np.median(late_errors)),
        "late_variation_per_s": float(np.abs(np.diff(late_errors)).sum() / span),
        "rebound": float(np.max(errors - np.minimum.accumulate(errors))),
        **extra,
    }


def converges(s: dict) -> bool:
    return s["settling_s"] is not None and s["final"] <= 0.1 * s["initial"]


def bounded(s: dict) -> bool:
    return s["late_max"] <= s["initial"]


def tracks(s: dict) -> bool:
    return bounded(s) and s["late_mean"] < 0.5 * s["initial"]


def trails(s: dict) -> bool:
    return s["late_signed_mean"] < -0.05 * s["initial"]


def _brief(s: dict, unit: str) -> dict:
    keys = ("initial", "final", "settling_s", "late_max", "late_mean", "rebound")
    keys += tuple(k for k in ("overshoot", "late_signed_mean") if k in s)
    out = {k: s.get(k) for k in keys}
    out["unit"] = unit
    return out


@dataclass(frozen=True)
class Claim:
    """One claim: its id, the thesis's words, the criterion and the decision function.

    `decide(cases, sweeps)` gets {case name: record} and {sweep name: record} restricted to
    nothing (it looks names up itself) and returns (holds, numbers); it raises KeyError
    for a missing case, which makes the claim undecided.
    """

    id: str
    text: str
    source: str
    criterion: str
    decide: Callable[[dict, dict], tuple[bool, dict]]


def _stats(cases: dict, name: str, quantity: str) -> dict:
    return cases[name]["stats"][quantity]


def _all_of(cases: dict, names: list[str], quantity: str, test) -> tuple[bool, dict]:
    unit = QUANTITIES[quantity]
    verdicts = {n: test(_stats(cases, n, quantity)) for n in names}
    numbers = {n: {"holds": verdicts[n], **_brief(_stats(cases, n, quantity), unit)} for n in names}
    failing = [n for n in names if not verdicts[n]]
    numbers["headline"] = f"{len(names) - len(failing)} of {len(names)} cases hold" + (
        "; failing: "
        + ", ".join(
            f"{n} (final {_fmt(_stats(cases, n, quantity)['final'])} {unit}, settling "
            f"{_secs(_stats(cases, n, quantity)['settling_s'])})"
            for n in failing[:6]
        )
        + (f" and {len(failing) - 6} more" if len(failing) > 6 else "")
        if failing
        else "; "
        + ", ".join(
            f"{n}: final {_fmt(_stats(cases, n, quantity)['final'])} {unit}, settling "
            f"{_secs(_stats(cases, n, quantity)['settling_s'])}"
            for n in names[:2]
        )
        + ("" if len(names) <= 2 else ", ...")
    )
    return all(verdicts.values()), numbers


def _fmt(value) -> str:
    if value is None:
        return "never"
    return f"{value:.3g}"


def _secs(value) -> str:
    return "never" if value is None else f"{value:.3g} s"


SIZE_CASES = [
    f"size_{motion}_{faces}_{noise}"
    for motion in ("stationary", "rotating", "translating", "rotating_translating")
    for faces in ("1f", "2f", "3f")
    for noise in ("no_noise", "noise")
] + ["size_stationary_noise", "size_rotating_translating_noise"]


def _size(cases, sweeps):
    return _all_of(cases, SIZE_CASES, "size", converges)


def _orientation_converges(cases, sweeps):
    names = ["orientation_stationary_current", "orientation_stationary_stored"]
    return _all_of(cases, names, "orientation", converges)


def _noise_floor(cases, sweeps):
    noisy = _stats(cases, "orientation_stationary_noise", "orientation")
    clean = _stats(cases, "orientation_stationary_current", "orientation")
    holds = bounded(noisy)
    numbers = {
        "orientation_stationary_noise": {"bounded": holds, **_brief(noisy, "deg")},
        "floor_deg (median |e| over the second half, with noise)": noisy["late_median"],
        "noise_free_final_deg": clean["final"],
    }
    if "orientation_stationary_noise_nowalk" in cases:
        nowalk = _stats(cases, "orientation_stationary_noise_nowalk", "orientation")
        numbers["supplementary: without the surface walk"] = {
            "bounded": bounded(nowalk),
            "floor_deg": nowalk["late_median"],
            **_brief(nowalk, "deg"),
        }
    numbers["headline"] = (
        f"with noise: max |e| over the second half {_fmt(noisy['late_max'])} deg vs e0 "
        f"{_fmt(noisy['initial'])} deg, floor {_fmt(noisy['late_median'])} deg (noise-free "
        f"final {_fmt(clean['final'])} deg)"
    )
    if "orientation_stationary_noise_nowalk" in cases:
        numbers["headline"] += f"; without the walk: floor {_fmt(nowalk['late_median'])} deg"
    return holds, numbers


def _rotating_lag(cases, sweeps):
    s = _stats(cases, "orientation_rotating_screw", "orientation")
    t, lag = tracks(s), trails(s)
    numbers = {
        "orientation_rotating_screw": {
            "tracks": t,
            "trails": lag,
            "jaggedness_deg_per_s (total variation over the second half)": s[
                "late_variation_per_s"
            ],
            **_brief(s, "deg"),
        }
    }
    if "orientation_rotating_screw_noise" in cases:
        n = _stats(cases, "orientation_rotating_screw_noise", "orientation")
        numbers["supplementary: with noise (fig. 4.12)"] = {
            "tracks": tracks(n),
            "trails": trails(n),
            "jaggedness_deg_per_s": n["late_variation_per_s"],
            **_brief(n, "deg"),
        }
    numbers["headline"] = (
        f"second half: max {_fmt(s['late_max'])}, mean {_fmt(s['late_mean'])} deg (e0 "
        f"{_fmt(s['initial'])} deg), mean phi {_fmt(s['late_signed_mean'])} deg; jaggedness "
        f"{_fmt(s['late_variation_per_s'])} deg/s"
    )
    if "orientation_rotating_screw_noise" in cases:
        numbers["headline"] += (
            f"; with noise: mean {_fmt(n['late_mean'])}, max {_fmt(n['late_max'])} deg"
        )
    return t and lag, numbers


def _twist_overshoot(cases, sweeps):
    screw = _stats(cases, "orientation_rotating_screw", "orientation")
    twist = _stats(cases, "orientation_rotating_twist", "orientation")
    holds = twist["overshoot"] > screw["overshoot"]
    numbers = {
        "overshoot_deg twist (fig. 4.11)": twist["overshoot"],
        "overshoot_deg screw (fig. 4.10)": screw["overshoot"],
        "rebound_deg twist": twist["rebound"],
        "rebound_deg screw": screw["rebound"],
        "orientation_rotating_twist": _brief(twist, "deg"),
        "orientation_rotating_screw": _brief(screw, "deg"),
    }
    if {"orientation_rotating_screw_noise", "orientation_rotating_twist_noise"} <= set(cases):
        ns = _stats(cases, "orientation_rotating_screw_noise", "orientation")
        nt = _stats(cases, "orientation_rotating_twist_noise", "orientation")
        numbers["supplementary: with noise (fig. 4.13 vs 4.12)"] = {
            "holds": nt["overshoot"] > ns["overshoot"],
            "overshoot_deg twist": nt["overshoot"],
            "overshoot_deg screw": ns["overshoot"],
            "rebound_deg twist": nt["rebound"],
            "rebound_deg screw": ns["rebound"],
        }
    numbers["headline"] = (
        f"overshoot twist {_fmt(twist['overshoot'])} deg vs screw "
        f"{_fmt(screw['overshoot'])} deg (rebound "
        f"{_fmt(twist['rebound'])} vs {_fmt(screw['rebound'])} deg)"
    )
    if "supplementary: with noise (fig. 4.13 vs 4.12)" in numbers:
        sup = numbers["supplementary: with noise (fig. 4.13 vs 4.12)"]
        numbers["headline"] += (
            f"; with noise: overshoot {_fmt(sup['overshoot_deg twist'])} vs "
            f"{_fmt(sup['overshoot_deg screw'])}"
        )
    return holds, numbers


def _position(works: list[str], fails: list[str]):
    def decide(cases, sweeps):
        verdicts, numbers = {}, {}
        for name in works + fails:
            s = _stats(cases, name, "position")
            ok = converges(s)
            verdicts[name] = ok if name in works else not ok
            numbers[name] = {
                "expected": "converges" if name in works else "does not converge",
                "converges": ok,
                "as_expected": verdicts[name],
                **_brief(s, "mm"),
            }
        numbers["headline"] = "; ".join(
            f"{n}: {_fmt(numbers[n]['initial'])} -> {_fmt(numbers[n]['final'])} mm "
            f"(settling {_secs(numbers[n]['settling_s'])}: "
            f"{'converges' if numbers[n]['converges'] else 'does not converge'})"
            for n in works + fails
        )
        return all(verdicts.values()), numbers

    return decide


# (orientation-only case, orientation+size case, criterion name, criterion) per condition.
OS_PAIRS = [
    ("orientation_stationary_current", "orientation_size_stationary", "converges", converges),
    ("orientation_stationary_noise", "orientation_size_stationary_noise", "bounded", bounded),
    ("orientation_rotating_screw", "orientation_size_rotating_screw", "tracks", tracks),
    ("orientation_rotating_twist", "orientation_size_rotating_twist", "tracks", tracks),
]


def _orientation_size(cases, sweeps):
    holds, numbers = True, {}
    for alone, together, label, test in OS_PAIRS:
        a = _stats(cases, alone, "orientation")
        o = _stats(cases, together, "orientation")
        s = _stats(cases, together, "size")
        works_alone = test(a)
        works_together = test(o) and converges(s)
        if works_alone and not works_together:
            holds = False
        numbers[together] = {
            "orientation criterion": label,
            "orientation alone works": works_alone,
            "orientation works (together)": test(o),
            "size converges (together)": converges(s),
            "together works": works_together,
            "orientation alone": _brief(a, "deg"),
            "orientation together": _brief(o, "deg"),
            "size together": _brief(s, "%"),
        }
    numbers["headline"] = "; ".join(
        f"{together}: alone {'works' if v['orientation alone works'] else 'fails'}, together "
        f"{'works' if v['together works'] else 'fails'} (orientation "
        f"{_fmt(v['orientation together']['final'])} deg, size "
        f"{_fmt(v['size together']['final'])} %)"
        for together, v in numbers.items()
    )
    return holds, numbers


def _tetrahedron(cases, sweeps):
    o = _stats(cases, "tetrahedron_no_noise", "orientation")
    s = _stats(cases, "tetrahedron_no_noise", "size")
    numbers = {
        "tetrahedron_no_noise": {
            "orientation converges": converges(o),
            "size converges": converges(s),
            "orientation": _brief(o, "deg"),
            "size": _brief(s, "%"),
        }
    }
    if "tetrahedron_noise" in cases:
        no, ns = (
            _stats(cases, "tetrahedron_noise", "orientation"),
            _stats(cases, "tetrahedron_noise", "size"),
        )
        numbers["supplementary: with noise"] = {
            "orientation bounded": bounded(no),
            "size converges": converges(ns),
            "orientation": _brief(no, "deg"),
            "size": _brief(ns, "%"),
        }
    numbers["headline"] = (
        f"no noise: orientation {_fmt(o['initial'])} -> {_fmt(o['final'])} deg (settling "
        f"{_secs(o['settling_s'])}), size {_fmt(s['initial'])} -> {_fmt(s['final'])} % "
        f"(settling {_secs(s['settling_s'])})"
    )
    if "tetrahedron_noise" in cases:
        numbers["headline"] += (
            f"; with noise: orientation {_fmt(no['final'])} deg, size {_fmt(ns['final'])} %"
        )
    return converges(o) and converges(s), numbers


def _sweep(cases, sweeps):
    record = sweeps["sweep_4_2_6"]
    fraction = record["fraction_converged"]
    numbers = dict(record)
    a, b = record["shape"]
    numbers["headline"] = (
        f"{a} x {b} cells: converged orientation {fraction['orientation']:.0%}, size "
        f"{fraction['size']:.0%}, both {fraction['both']:.0%}; median settling orientation "
        f"{_secs(record['settling_orientation']['median_s'])}, size "
        f"{_secs(record['settling_size']['median_s'])}"
    )
    if "sweep_4_2_6_no_noise" in sweeps:
        clean = sweeps["sweep_4_2_6_no_noise"]["fraction_converged"]
        numbers["supplementary: without noise (sweep_4_2_6_no_noise)"] = clean
        numbers["headline"] += (
            f"; without noise: orientation {clean['orientation']:.0%}, size "
            f"{clean['size']:.0%}, both {clean['both']:.0%}"
        )
    return fraction["both"] == 1.0, numbers


def _symmetry(cases, sweeps):
    record = sweeps["symmetry"]
    return bool(record["holds"]), dict(record)


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "size_converges",
        "Size: converges stationary and moving, with and without noise, 1-3 faces visible.",
        "4.2.4, figs. 4.17, 4.18",
        f"size {CONVERGES}, in every case of size_matrix.toml and figs. 4.17/4.18 "
        "(only the size corrected; the observer is given the true motion)",
        _size,
    ),
    Claim(
        "orientation_screw_converges",
        "Orientation via screw: converges (stationary, no noise).",
        "4.2.2, fig. 4.8",
        f"orientation {CONVERGES}, with 'current' and with 'stored' predictions",
        _orientation_converges,
    ),
    Claim(
        "orientation_noise_floor",
        "Orientation via screw: a noise floor with noise.",
        "4.2.2, fig. 4.9",
        f"orientation {BOUNDED} with the Hokuyo noise (stable); the floor is the median |e| "
        "over the second half. The run without the surface walk is reported, not decided on.",
        _noise_floor,
    ),
    Claim(
        "orientation_screw_rotating_tracks_with_lag",
        'Orientation via screw, rotating: tracks with lag ("jagged").',
        "4.2.2, fig. 4.10",
        f"orientation {TRACKS}, and {TRAILS}; jaggedness (total variation per second over the "
        "second half) is reported, not decided on. Fig. 4.12 (noise) is reported.",
        _rotating_lag,
    ),
    Claim(
        "orientation_twist_more_overshoot",
        "Orientation via twist: more overshoot (than via screw).",
        "4.2.2, figs. 4.11 vs 4.10",
        f"orientation {OVERSHOOT}: larger through the twist than through the screw (rotating, no "
        "noise); the rebound and the noisy pair (4.13 vs 4.12) are reported",
        _twist_overshoot,
    ),
    Claim(
        "position_one_face_only",
        "Position (thesis update): works with 1 face visible only (no noise).",
        "4.2.3, fig. 4.14",
        f"position {CONVERGES} with 1 face, and does not converge with 2 or 3 faces",
        _position(["position_1face"], ["position_2faces", "position_3faces"]),
    ),
    Claim(
        "position_one_face_only_noise",
        "Position (thesis update): works with 1 face visible only (with noise).",
        "4.2.3, figs. 4.15, 4.16",
        f"position {CONVERGES} with 1 face, and does not converge with 2 or 3 faces",
        _position(["position_1face_noise"], ["position_2faces_noise", "position_3faces_noise"]),
    ),
    Claim(
        "orientation_size_where_orientation_works",
        "Orientation + size together: work where orientation alone works.",
        "4.2.5, figs. 4.19-4.21",
        "for each condition (stationary; stationary with noise; rotating via screw; rotating "
        "via twist) where orientation alone meets its criterion (converges; bounded; tracks; "
        f"tracks), orientation with size meets it too and size {CONVERGES}",
        _orientation_size,
    ),
    Claim(
        "tetrahedron_works",
        "Tetrahedron target works.",
        "4.2.7, fig. 4.22",
        f"orientation and size {CONVERGES} (stationary, no noise); the noisy run is reported",
        _tetrahedron,
    ),
    Claim(
        "sweep_time_to_5pct",
        "4.2.6: time to within 5% over a grid of initial angle and size errors "
        "(stationary, orientation and size, with noise).",
        "4.2.6",
        "every cell of the grid settles (orientation and size within 5% of their initial "
        "errors to the end of the run); the fractions and settling times are reported",
        _sweep,
    ),
    Claim(
        "orientation_error_modulo_symmetry",
        "Orientation error is measured modulo the target's rotational symmetries "
        "(24 for a cube, 12 for a regular tetrahedron).",
        "THESIS-NOTES, Results (4.2)",
        "the groups have 24 and 12 distinct proper rotations, are closed under products, map "
        "the target's vertices onto themselves, and orientation_error(R g, R) < 1e-9 rad for "
        "every g",
        _symmetry,
    ),
)

CLAIM_IDS = tuple(claim.id for claim in CLAIMS)


def evaluate(cases: dict[str, dict], sweeps: dict[str, dict]) -> list[dict[str, Any]]:
    """Decide every claim; returns one dict per claim (id, claim, source, criterion, holds,
    numbers). `holds` is None (undecided) when a case it needs is missing."""
    out = []
    for claim in CLAIMS:
        try:
            holds, numbers = claim.decide(cases, sweeps)
            holds = bool(holds)
        except KeyError as missing:
            holds, numbers = None, {"missing": f"case or sweep {missing} was not run"}
        out.append(
            {
                "id": claim.id,
                "claim": claim.text,
                "source": claim.source,
                "criterion": claim.criterion,
                "holds": holds,
                "numbers": numbers,
            }
        )
    return out
