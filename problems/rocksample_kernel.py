"""The fused RockSample rollout compiled (issue 23, "a fused hot path"; issue 22's task rows): every step of
every leaf's rollout in one call of a small C function, instead of ~60 numpy calls per step.

:class:`problems.rocksample.RockSampleRollout` steps the default policy (the section 4.3 heuristic's
preferred set, one action drawn uniformly among it) and the closed-form ``G1`` (eq. (8)-(9)) on the rover's
cell and the rock marginals; :class:`problems.rocksample._RockWalkNumpy` does it with numpy over all rows,
a step at a time, so a step costs a few dozen numpy calls (~1-3 us each) on arrays of a few dozen rows. The
C function here does the same arithmetic in a loop over steps and rows: the same rule, the same ``G1``
terms in the same order, the same random numbers (one ``torch.rand`` block drawn from the search's
generator, read in the order the numpy walk draws them: step by step, row by row, ``U`` per row), so a
seeded search takes the same decisions; the values agree to 1e-12 (``tests/test_rocksample_kernel.py``;
``log`` may differ from numpy's in the last bit).

Built at first use with the system C compiler by :mod:`torchact.ckernel` (``$CC``, else ``cc``; ``-O2
-ffp-contract=off``, no fast-math) into ``$TORCHACT_CACHE`` (else ``~/.cache/torchact``, else the temp dir),
keyed by a hash of the source and flags, written atomically (parallel workers may build it at once), and
loaded with :mod:`ctypes`: no torch headers and no build step at install, so it builds in well under a second where
``torch.utils.cpp_extension`` compiles the torch headers for tens of seconds (docs/performance.md §11).
Without a compiler, :func:`load` returns ``None`` and says why in :data:`REASON`; the numpy walk is used.
"""
from __future__ import annotations

import ctypes
from typing import Optional

import numpy as np

from torchact.ckernel import load_once, pointer as _p

__all__ = ["SOURCE", "load", "REASON", "rollout"]

SOURCE = r"""
#include <stdint.h>
#include <math.h>
#include <string.h>
#include <stdlib.h>

enum { NORTH = 0, SOUTH = 1, EAST = 2, WEST = 3, SAMPLE = 4, GOOD = 1, BAD = 2 };

/* the section 4.3 rule (RockSampleHeuristic.preferred_numpy, rule "paper"), one row: pref[U] */
static void preferred(int64_t p, const double *P, int64_t k, int64_t U, int64_t cells, int64_t side,
                      const double *accuracy, const int64_t *rx, const int64_t *ry, const int64_t *rock_cell,
                      double tol, char *pref, char *check, char *worth, int64_t *dist)
{
    int64_t pc = p < cells ? p : cells;
    const double *acc = accuracy + pc * k;
    int64_t x = p % side, y = p / side, mind = (int64_t)1 << 30;
    int any_worth = 0, on_unknown = 0, sample_now = 0;
    memset(pref, 0, (size_t)U);
    for (int64_t i = 0; i < k; i++) {
        double g = P[i], mn = g < 1 - g ? g : 1 - g;
        check[i] = mn > (1 - acc[i]) + tol;
        worth[i] = (g >= 0.5) && (g > tol);
        int64_t dx = rx[i] - x, dy = ry[i] - y;
        dist[i] = worth[i] ? llabs(dx) + llabs(dy) : ((int64_t)1 << 30);
        if (dist[i] < mind) mind = dist[i];
        any_worth |= worth[i];
        pref[5 + i] = check[i];
        if (p == rock_cell[i] && check[i]) on_unknown = 1;
        if (p == rock_cell[i] && g >= 1 - tol) sample_now = 1;
    }
    for (int64_t i = 0; i < k; i++) {
        if (!(worth[i] && dist[i] == mind)) continue;
        int64_t dx = rx[i] - x, dy = ry[i] - y;
        if (dy > 0) pref[NORTH] = 1;
        if (dy < 0) pref[SOUTH] = 1;
        if (dx > 0) pref[EAST] = 1;
        if (dx < 0) pref[WEST] = 1;
    }
    if (!any_worth) pref[EAST] = 1;
    if (on_unknown) {
        memset(pref, 0, (size_t)U);
        for (int64_t i = 0; i < k; i++) pref[5 + i] = (p == rock_cell[i]) && check[i];
    }
    if (sample_now) {
        memset(pref, 0, (size_t)U);
        pref[SAMPLE] = 1;
    }
    int any = 0;
    for (int64_t a = 0; a < U; a++) any |= pref[a];
    if (!any) pref[EAST] = 1;
    if (p >= cells) memset(pref, 1, (size_t)U);
}

/* the target rule (RockSampleRollout.preferred_target, --rollout-policy target), one row: a rock known good
   here: sample; an undecided rock here: check it; else the moves towards the best of "collect rock i, then
   exit" (P_i dpow[d_i + 1] + dpow[d_i + side - x_i]) and "exit now" (dpow[side - x - 1]), east for the exit */
static void preferred_target(int64_t p, const double *P, int64_t k, int64_t U, int64_t cells, int64_t side,
                             const int64_t *rx, const int64_t *ry, const int64_t *rock_cell, double tol,
                             const double *dpow, char *pref)
{
    memset(pref, 0, (size_t)U);
    if (p >= cells) { memset(pref, 1, (size_t)U); return; }
    int64_t x = p % side, y = p / side, target = -1;
    for (int64_t i = 0; i < k; i++)
        if (p == rock_cell[i] && P[i] >= 1 - tol) { pref[SAMPLE] = 1; return; }
    for (int64_t i = 0; i < k; i++)
        if (p == rock_cell[i] && P[i] > tol) { pref[5 + i] = 1; return; }
    double best = dpow[side - x - 1];
    for (int64_t i = 0; i < k; i++) {
        if (!(P[i] > tol) || p == rock_cell[i]) continue;
        int64_t d = llabs(rx[i] - x) + llabs(ry[i] - y);
        double v = P[i] * dpow[d + 1] + dpow[d + side - rx[i]];
        if (v > best) { best = v; target = i; }
    }
    if (target < 0) { pref[EAST] = 1; return; }
    int64_t dx = rx[target] - x, dy = ry[target] - y;
    if (dy > 0) pref[NORTH] = 1;
    if (dy < 0) pref[SOUTH] = 1;
    if (dx > 0) pref[EAST] = 1;
    if (dx < 0) pref[WEST] = 1;
}

static double safe_log(double x, double eps) { return log(x > eps ? x : eps); }

/* every step of every row's rollout on predicted beliefs (RockSampleRollout / _RockWalkNumpy.step with
   rollout "predicted" and checks "predicted"): value[r] = sum_{j < L[r]} dj[j] G1_j, last[r] = G1_{L[r]-1}.
   pos [n] and pg [n, k] are updated in place; u holds sum(L) * U uniforms, read step by step, row by row. */
int64_t rs_rollout(int64_t n, int64_t k, int64_t U, int64_t cells, int64_t side, int64_t *pos, double *pg,
                   const int64_t *L, int64_t Lmax, const double *u, const double *dj, int64_t use_prior, double tol,
                   const double *accuracy, const int64_t *rx, const int64_t *ry, const int64_t *rock_cell,
                   const int64_t *npos, const double *G0, const double *lnCs, const double *lnCr,
                   const int64_t *rock_at, const double *acc, const double *H, double eps,
                   int64_t target_rule, const double *dpow, double *value, double *last)
{
    int64_t P1 = cells + 1, off = 0;
    char *pref = malloc((size_t)U), *check = malloc((size_t)k), *worth = malloc((size_t)k);
    int64_t *dist = malloc(sizeof(int64_t) * (size_t)k);
    double *pending = calloc((size_t)(n > 0 ? n : 1), sizeof(double));
    if (!pref || !check || !worth || !dist || !pending) {
        free(pref); free(check); free(worth); free(dist); free(pending); return -1;
    }
    for (int64_t j = 0; j < Lmax; j++) {
        for (int64_t r = 0; r < n; r++) {
            if (L[r] <= j) continue;
            int64_t p = pos[r];
            double *Pr = pg + r * k;
            const double *uu = u + off;
            off += U;
            int64_t a = 0;
            double best = -2.0;
            if (use_prior && target_rule)
                preferred_target(p, Pr, k, U, cells, side, rx, ry, rock_cell, tol, dpow, pref);
            else if (use_prior)
                preferred(p, Pr, k, U, cells, side, accuracy, rx, ry, rock_cell, tol, pref, check, worth, dist);
            for (int64_t b = 0; b < U; b++) {
                double v = (!use_prior || pref[b]) ? uu[b] : -1.0;
                if (v > best) { best = v; a = b; }
            }
            double g = G0[a * P1 + p];
            if (a >= 5 && p < cells) {                       /* eq. (8)-(9): the sensor's risk + H(a) */
                int64_t i = a - 5;
                double Pi = Pr[i], ac = acc[p * k + i];
                double og = Pi * ac + (1 - Pi) * (1 - ac);
                double ob = Pi * (1 - ac) + (1 - Pi) * ac;
                g += og * (safe_log(og, eps) - lnCs[i * 3 + GOOD]) + ob * (safe_log(ob, eps) - lnCs[i * 3 + BAD])
                     + H[p * k + i];
            }
            int64_t ri = rock_at[p];
            if (a == SAMPLE && ri >= 0) {                    /* eq. (8): the reward's risk */
                double Pi = Pr[ri];
                g += (1 - Pi) * (safe_log(1 - Pi, eps) - lnCr[0]) + Pi * (safe_log(Pi, eps) - lnCr[2]);
                Pr[ri] = 0.0;                                /* a sampled rock turns bad */
            }
            g += pending[r];                                 /* the target rule: last step's expected sample */
            pending[r] = 0.0;
            value[r] += dj[j] * g;
            last[r] = g;
            pos[r] = npos[a * P1 + p];
            if (target_rule && a >= 5 && p < cells) {        /* an exact reading on the rock's cell: expected */
                int64_t i = a - 5;
                double Pi = Pr[i];
                if (p == rock_cell[i] && Pi > 0 && Pi < 1) {
                    pending[r] = Pi * (lnCr[1] - lnCr[2]);
                    Pr[i] = 0.0;
                }
            }
        }
    }
    free(pref); free(check); free(worth); free(dist); free(pending);
    return off;
}
"""

#: why :func:`load` returned ``None`` (empty while it has not, or when it loaded)
REASON = ""
_LIB: Optional[ctypes.CDLL] = None
_TRIED = False

_i64 = ctypes.c_int64
_dbl = ctypes.c_double
_ptr = ctypes.c_void_p


def _setup(lib: ctypes.CDLL) -> None:
    f = lib.rs_rollout
    f.restype = _i64
    f.argtypes = [_i64, _i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _i64, _ptr, _ptr, _i64, _dbl,
                  _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _dbl, _i64, _ptr, _ptr,
                  _ptr]


def load() -> Optional[ctypes.CDLL]:
    """The compiled rollout (built on first use, then cached: :func:`torchact.ckernel.load_once`), or
    ``None`` with :data:`REASON` set."""
    return load_once(globals(), "rs_rollout", SOURCE, _setup, "the compiled RockSample rollout")


def rollout(lib: ctypes.CDLL, tables: dict, *, k: int, U: int, cells: int, side: int, pos: np.ndarray,
            pg: np.ndarray, L: np.ndarray, u: np.ndarray, dj: np.ndarray, prior, eps: float,
            target: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run :data:`SOURCE`'s ``rs_rollout``: ``(value [n], last [n], pos [n], pg [n, k])``, the last two the
    cells and marginals after the rollout (contiguous copies of the inputs, stepped in place). ``target``: the
    discount's powers ``delta^j`` (``j < 3 side + 2``) for the target rule (``--rollout-policy target``, with the
    on-cell check resolved in expectation), ``None`` for the heuristic's rule.
    ``tables``: :class:`problems.rocksample.RockSampleRollout`'s numpy tables; ``prior``: the heuristic (its
    ``tol`` and layout) or ``None`` (uniform)."""
    n = pos.shape[0]
    c = np.ascontiguousarray
    pos, pg, L, u, dj = c(pos, np.int64), c(pg, np.float64), c(L, np.int64), c(u, np.float64), c(dj, np.float64)
    if pos.size and (pos.min() < 0 or pos.max() > cells):
        raise ValueError(f"rollout cells must be in [0, {cells}], got {pos.min()}..{pos.max()}")
    if u.size != int(L.sum()) * U:
        raise ValueError(f"rollout needs sum(L) * U = {int(L.sum()) * U} uniforms, got {u.size}")
    value, last = np.zeros(n), np.zeros(n)
    T = tables
    args = [T[name] for name in ("accuracy", "rx", "ry", "rock_cell", "npos", "G0", "lnCs", "lnCr", "rock_at",
                                 "acc", "H")]
    if target is not None:
        target = c(target, np.float64)
        if target.size < 3 * side + 2:
            raise ValueError(f"the target rule needs {3 * side + 2} powers of the discount, got {target.size}")
    used = lib.rs_rollout(n, k, U, cells, side, _p(pos), _p(pg), _p(L), int(L.max()) if n else 0, _p(u), _p(dj),
                          int(prior is not None), float(prior.tol) if prior is not None else 0.0,
                          *[_p(a) for a in args], eps, int(target is not None),
                          _p(target) if target is not None else 0, _p(value), _p(last))
    if used < 0:
        raise MemoryError("the compiled RockSample rollout could not allocate its scratch rows")
    return value, last, pos, pg
