"""Experiments of the thesis's section 4.2: the cases of figures 4.8-4.22, the claims they
test, and the initial-condition sweep of 4.2.6.

- `experiments.cases`: the case configurations (`configs/*.toml` with an `[experiment]`
  table), parsed and validated.
- `experiments.claims`: the thesis's claims (THESIS-NOTES "Results (4.2)"), each with an
  explicit criterion, decided from the cases' numbers.
- `experiments.sweep`: the grid of initial angle x size errors (`jaxscan sweep`).
- `experiments.reproduce`: `python -m experiments.reproduce [--quick] [--out DIR]` runs them
  all and writes REPORT.md, claims.json and per-case summaries and figures.
"""
