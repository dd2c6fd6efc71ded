"""The learned leaf's RockSample features in one pass over the search's own belief arrays (issue 27, item 3).

:func:`torchact.amortised.rock_step_features` defines the size-free features (per rock ``[P(good), dx / S,
dy / S, d / S, on the rock, (n - x_rock) / S, q^d, P(good) q^d]``, globally ``[P(exit), (n - E x) / S,
q^(n - E x), n / S, k / S, r / d_max, one-hot r]``). On the search's hot path (one call per iteration over
that iteration's new leaves) the torch path costs ~40 small tensor operations per call, ~8 µs per leaf, about
the exact EFE's own cost per simulation. This module computes the same numbers, in float64, from the
leaves' belief arrays as the search stores them: the position factor (sparse ``(index, value)`` pairs or a
dense marginal over the ``n^2 + 1`` states, the exit last) and each rock's dense marginal ``[M, 2]``
(``P(good)`` is column 1), with one C99 function (:mod:`torchact.ckernel`'s build machinery, built on first
use and cached) or, without a compiler or with ``TORCHACT_FEATURE_KERNEL=0``, the numpy path below. Both
equal :func:`~torchact.amortised.rock_step_features` at float64 to 1e-12 (``tests/test_feature_kernel.py``).

``E x, E y`` are the belief's expected column and row over the grid cells (the exit weighs 0), as
:func:`train.selfplay.belief_rows` writes them into the labels.
"""
from __future__ import annotations

import ctypes
import os
from typing import Optional, Sequence

import numpy as np
import torch

from .ckernel import load_once

__all__ = ["load", "REASON", "rock_features", "rock_features_numpy", "glob_width", "PER_ROCK", "LeafKernel"]

#: per-rock feature columns (:func:`torchact.amortised.rock_step_features`)
PER_ROCK = 8

SOURCE = r"""
#pragma GCC optimize ("tree-vectorize")
#include <math.h>
#include <stdint.h>

/* the network's loops in an AVX2 clone too, chosen at load time where the CPU has it (x86-64, GCC or clang) */
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__)) && !defined(TORCHACT_NO_CLONES)
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

/* the size-free RockSample leaf features of M beliefs (torchact/feature_kernel.py): float64 out */
void rock_step_features(int64_t M, int64_t k, int64_t n, int64_t dmax, int64_t Kp,
                        const double *pos_val, const int64_t *pos_idx, const double *const *good,
                        const double *rx, const double *ry, const int64_t *remaining,
                        double scale, double prox, double *glob, double *rock) {
    const int64_t cells = n * n, G = 5 + dmax + 2;
    const double lp = log(prox);   /* prox^d as exp(d ln prox): pow is ~3x slower; equal to 1e-15 */
    for (int64_t m = 0; m < M; m++) {
        double ex = 0.0, ey = 0.0, pexit = 0.0;
        for (int64_t j = 0; j < Kp; j++) {
            const int64_t s = pos_idx ? pos_idx[m * Kp + j] : j;
            const double v = pos_val[m * Kp + j];
            if (s < cells) { ex += v * (double)(s % n); ey += v * (double)(s / n); }
            else pexit += v;
        }
        double *r = rock + m * k * 8;
        for (int64_t i = 0; i < k; i++, r += 8) {
            const double g = good[i][2 * m + 1];
            const double dx = rx[i] - ex, dy = ry[i] - ey;
            const double d = fabs(dx) + fabs(dy), near = exp(d * lp);
            r[0] = g; r[1] = dx / scale; r[2] = dy / scale; r[3] = d / scale; r[4] = d < 1e-3 ? 1.0 : 0.0;
            r[5] = ((double)n - rx[i]) / scale; r[6] = near; r[7] = g * near;
        }
        double *o = glob + m * G;
        const double out = (double)n - ex;
        int64_t rem = remaining[m];
        rem = rem < 0 ? 0 : (rem > dmax ? dmax : rem);
        o[0] = pexit; o[1] = out / scale; o[2] = exp(out * lp); o[3] = (double)n / scale; o[4] = (double)k / scale;
        o[5] = (double)rem / (double)dmax;
        for (int64_t j = 0; j <= dmax; j++) o[6 + j] = 0.0;
        o[6 + rem] = 1.0;
    }
}

/* y = act(b + x Wt), Wt [nin, nout] row-major (a torch Linear's weight transposed), float32 as torch's
   network: an axpy over the outputs (vectorised) */
static inline void dense(const float *x, int64_t nin, const float *Wt, const float *b, int64_t nout, float *y, int act,
                         int sparse) {
    for (int64_t j = 0; j < nout; j++) y[j] = b[j];
    for (int64_t i = 0; i < nin; i++) {
        const float xi = x[i];
        if (sparse && xi == 0.0f) continue;            /* the global features: the one-hot of r is mostly 0 */
        const float *w = Wt + i * nout;
        for (int64_t j = 0; j < nout; j++) y[j] += xi * w[j];
    }
    if (act == 1) { for (int64_t j = 0; j < nout; j++) y[j] = y[j] > 0.0f ? y[j] : 0.0f; }
    else if (act == 2) { for (int64_t j = 0; j < nout; j++) y[j] = y[j] / (1.0f + expf(-y[j])); }
}

/* The network's layers for widths 16, 32, 64 or 128 (8 NV floats): the accumulators in NV eight-float vectors
   (GCC / clang vector extensions; the loops over them unrolled, which -O2 does not do by itself, so that they stay
   in registers), every output summed in the order dense() sums it, so the same float32 numbers bit for bit. */
typedef float v8f __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4), may_alias));
typedef int32_t v8i __attribute__((vector_size(32)));
#define UNROLL _Pragma("GCC unroll 16")
/* max(x, 0) as the scalar x > 0 ? x : 0 (NaN and -0 give +0) */
#define RELU8(x) ((v8f)((v8i)(x) & ((x) > zero)))
#define LOAD8(p) (*(const v8u *)(p))
static int64_t vec_width(int64_t h) {
    return (h == 16 || h == 32 || h == 64 || h == 128) ? h / 8 : 0;
}
/* dense() with nout = 8 NV and act 0 (none) or 1 (ReLU) */
#define DENSE_V(NV)                                                                                             \
CLONES static void dense_##NV(const float *x, int64_t nin, const float *Wt, const float *b, float *y, int act,  \
                              int sparse) {                                                                     \
    v8f acc[NV], zero = {0, 0, 0, 0, 0, 0, 0, 0};                                                               \
    UNROLL for (int v = 0; v < NV; v++) acc[v] = LOAD8(b + 8 * v);                                              \
    for (int64_t i = 0; i < nin; i++) {                                                                         \
        const float xi = x[i];                                                                                  \
        if (sparse && xi == 0.0f) continue;                                                                     \
        const float *w = Wt + i * 8 * NV;                                                                       \
        UNROLL for (int v = 0; v < NV; v++) acc[v] += xi * LOAD8(w + 8 * v);                                    \
    }                                                                                                           \
    UNROLL for (int v = 0; v < NV; v++) *(v8u *)(y + 8 * v) = act == 1 ? RELU8(acc[v]) : acc[v];                \
}
/* phi on one row's k rocks, ReLU, two layers of width 8 NV, R rocks at a time (their chains of additions
   interleaved; R = 2 where the accumulators fit the registers): total[8 NV] += each rock's output, in rock order */
#define PHI_ROCKS(NV, R)                                                                                        \
CLONES static void phi_rocks_##NV(int64_t k, int64_t P, const double *rock, const float *gvec,                 \
                                  const float *W0, const float *W1, const float *B1, float *total) {           \
    v8f g[NV], t[NV], zero = {0, 0, 0, 0, 0, 0, 0, 0};                                                          \
    float a[R][8 * NV];                                                                                         \
    UNROLL for (int v = 0; v < NV; v++) { g[v] = LOAD8(gvec + 8 * v); t[v] = LOAD8(total + 8 * v); }            \
    for (int64_t i0 = 0; i0 < k; i0 += R) {                                                                     \
        const int64_t nr = k - i0 < R ? k - i0 : R;                                                             \
        v8f acc[R][NV];                                                                                         \
        UNROLL for (int s = 0; s < R; s++) UNROLL for (int v = 0; v < NV; v++) acc[s][v] = g[v];                \
        for (int64_t q = 0; q < P; q++) {                                                                       \
            const float *w = W0 + q * 8 * NV;                                                                   \
            UNROLL for (int s = 0; s < R; s++) {                                                                \
                const float rq = (float)rock[(s < nr ? i0 + s : i0) * P + q];                                   \
                UNROLL for (int v = 0; v < NV; v++) acc[s][v] += rq * LOAD8(w + 8 * v);                         \
            }                                                                                                   \
        }                                                                                                       \
        UNROLL for (int s = 0; s < R; s++) UNROLL for (int v = 0; v < NV; v++) {                                \
            *(v8u *)(a[s] + 8 * v) = RELU8(acc[s][v]); acc[s][v] = LOAD8(B1 + 8 * v); }                         \
        for (int64_t j = 0; j < 8 * NV; j++) {                                                                  \
            const float *w = W1 + j * 8 * NV;                                                                   \
            UNROLL for (int s = 0; s < R; s++) {                                                                \
                const float aj = a[s][j];                                                                       \
                UNROLL for (int v = 0; v < NV; v++) acc[s][v] += aj * LOAD8(w + 8 * v);                         \
            }                                                                                                   \
        }                                                                                                       \
        for (int s = 0; s < nr; s++) UNROLL for (int v = 0; v < NV; v++) t[v] += RELU8(acc[s][v]);             \
    }                                                                                                           \
    UNROLL for (int v = 0; v < NV; v++) *(v8u *)(total + 8 * v) = t[v];                                         \
}
DENSE_V(2)
DENSE_V(4)
DENSE_V(8)
DENSE_V(16)
PHI_ROCKS(2, 2)
PHI_ROCKS(4, 2)
PHI_ROCKS(8, 1)
PHI_ROCKS(16, 1)
/* dense() through dense_NV where the width has one (act 0 or 1), else dense() */
static void dense_any(const float *x, int64_t nin, const float *Wt, const float *b, int64_t nout, float *y, int act,
                      int sparse) {
    switch (act <= 1 ? vec_width(nout) : 0) {
    case 2: dense_2(x, nin, Wt, b, y, act, sparse); break;
    case 4: dense_4(x, nin, Wt, b, y, act, sparse); break;
    case 8: dense_8(x, nin, Wt, b, y, act, sparse); break;
    case 16: dense_16(x, nin, Wt, b, y, act, sparse); break;
    default: dense(x, nin, Wt, b, nout, y, act, sparse);
    }
}
/* LeafNet(kind "sets") on M rows of features glob [M, G], rock [M, k, P] (float64, read as float32): phi's
   first layer split into its rock rows (Wt[0:P]) and its global rows (Wt[P:P+G], once per row), phi's further
   layers per rock, the pool (mean, or mean and sum / scale), rho; out [M] = raw * y_std + y_mean (float64).
   dims: phi's widths (nphi), then rho's (nrho, the last 1); W[l], B[l]: layer l's transposed weight and bias
   (phi's, then rho's). vector: the layers whose widths have a vector form (dense_NV, phi_rocks_NV) through it, the
   same numbers; 0: the scalar loops throughout. */
CLONES void set_net(int64_t M, int64_t k, int64_t P, int64_t G, const double *glob, const double *rock,
             int64_t nphi, int64_t nrho, const int64_t *dims, const float *const *W, const float *const *B,
             int64_t act, int64_t sum_pool, int64_t vector, double scale, double y_std, double y_mean, double *out) {
    int64_t wmax = G + 2;
    for (int64_t l = 0; l < nphi + nrho; l++) wmax = dims[l] > wmax ? dims[l] : wmax;
    const int64_t H = dims[nphi - 1], pooled = sum_pool ? 2 * H : H, h0 = dims[0];
    float gvec[wmax], a[wmax], c[wmax], total[wmax], x[pooled + G], r[P];
    void (*const lin)(const float *, int64_t, const float *, const float *, int64_t, float *, int, int) =
        vector ? dense_any : dense;                    /* every layer but phi's per-rock ones */
    const int64_t nv = (vector && nphi == 2 && act == 1 && h0 == H) ? vec_width(h0) : 0;
    for (int64_t m = 0; m < M; m++) {
        for (int64_t j = 0; j < G; j++) x[pooled + j] = (float)glob[m * G + j];
        lin(x + pooled, G, W[0] + P * h0, B[0], h0, gvec, 0, 1);   /* the global rows' part, with the bias */
        for (int64_t j = 0; j < H; j++) total[j] = 0.0f;
        if (nv) {                                      /* ReLU, two phi layers of one width: in registers */
            const double *rk = rock + m * k * P;
            switch (nv) {
            case 2: phi_rocks_2(k, P, rk, gvec, W[0], W[1], B[1], total); break;
            case 4: phi_rocks_4(k, P, rk, gvec, W[0], W[1], B[1], total); break;
            case 8: phi_rocks_8(k, P, rk, gvec, W[0], W[1], B[1], total); break;
            default: phi_rocks_16(k, P, rk, gvec, W[0], W[1], B[1], total); break;
            }
        } else
        for (int64_t i = 0; i < k; i++) {
            for (int64_t q = 0; q < P; q++) r[q] = (float)rock[(m * k + i) * P + q];
            for (int64_t j = 0; j < h0; j++) a[j] = gvec[j];
            for (int64_t q = 0; q < P; q++) {
                const float rq = r[q];
                const float *w = W[0] + q * h0;
                for (int64_t j = 0; j < h0; j++) a[j] += rq * w[j];
            }
            if (act == 1) { for (int64_t j = 0; j < h0; j++) a[j] = a[j] > 0.0f ? a[j] : 0.0f; }
            else { for (int64_t j = 0; j < h0; j++) a[j] = a[j] / (1.0f + expf(-a[j])); }
            float *cur = a, *nxt = c;
            for (int64_t l = 1; l < nphi; l++) {
                dense(cur, dims[l - 1], W[l], B[l], dims[l], nxt, (int)act, 0);
                float *t = cur; cur = nxt; nxt = t;
            }
            for (int64_t j = 0; j < H; j++) total[j] += cur[j];
        }
        for (int64_t j = 0; j < H; j++) x[j] = total[j] / (float)k;
        if (sum_pool) for (int64_t j = 0; j < H; j++) x[H + j] = total[j] / (float)scale;
        const float *cur = x;
        int64_t width = pooled + G;
        float *bufs[2] = {a, c};
        for (int64_t l = 0; l < nrho; l++) {
            float *nxt = bufs[l % 2];
            lin(cur, width, W[nphi + l], B[nphi + l], dims[nphi + l], nxt, l + 1 < nrho ? (int)act : 0, l == 0);
            cur = nxt; width = dims[nphi + l];
        }
        out[m] = (double)cur[0] * y_std + y_mean;
    }
}

/* the whole learned leaf of M beliefs: the features into the scratch glob / rock, the network, and the value
   V = h[depth] * net (h: the horizon weights by depth, depth clamped to [0, dmax]) */
void leaf_values(int64_t M, int64_t k, int64_t n, int64_t dmax, int64_t Kp,
                 const double *pos_val, const int64_t *pos_idx, const double *const *good,
                 const double *rx, const double *ry, const int64_t *depth, int64_t *remaining,
                 double scale, double prox, double *glob, double *rock,
                 int64_t nphi, int64_t nrho, const int64_t *dims, const float *const *W, const float *const *B,
                 int64_t act, int64_t sum_pool, int64_t vector, double y_std, double y_mean, const double *h,
                 double *out) {
    for (int64_t m = 0; m < M; m++) {
        int64_t d = depth[m] < 0 ? 0 : (depth[m] > dmax ? dmax : depth[m]);
        remaining[m] = dmax - d;
    }
    rock_step_features(M, k, n, dmax, Kp, pos_val, pos_idx, good, rx, ry, remaining, scale, prox, glob, rock);
    set_net(M, k, 8, 5 + dmax + 2, glob, rock, nphi, nrho, dims, W, B, act, sum_pool, vector, scale, y_std, y_mean,
            out);
    for (int64_t m = 0; m < M; m++) out[m] *= h[dmax - remaining[m]];
}
"""

#: why :func:`load` returned ``None`` (empty while it has not, or when it loaded)
REASON = ""
_LIB: Optional[ctypes.CDLL] = None
_TRIED = False
_i64, _dbl, _ptr = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p


def _setup(lib: ctypes.CDLL) -> None:
    f = lib.rock_step_features
    f.restype = None
    f.argtypes = [_i64] * 5 + [_ptr] * 6 + [_dbl, _dbl] + [_ptr] * 2
    f = lib.set_net
    f.restype = None
    f.argtypes = [_i64] * 4 + [_ptr] * 2 + [_i64] * 2 + [_ptr] * 3 + [_i64] * 3 + [_dbl] * 3 + [_ptr]
    f = lib.leaf_values
    f.restype = None
    f.argtypes = [_i64] * 5 + [_ptr] * 7 + [_dbl] * 2 + [_ptr] * 2 + [_i64] * 2 + [_ptr] * 3 + [_i64] * 3 + \
        [_dbl] * 2 + [_ptr] * 2


def load() -> Optional[ctypes.CDLL]:
    """The compiled feature kernel (built on first use, then cached), or ``None`` with :data:`REASON` set;
    ``TORCHACT_FEATURE_KERNEL=0`` gives ``None`` (the numpy path)."""
    if os.environ.get("TORCHACT_FEATURE_KERNEL", "1") == "0":
        return None
    return load_once(globals(), "rock_features", SOURCE, _setup, "the compiled feature kernel")


def glob_width(dmax: int) -> int:
    return 5 + int(dmax) + 2


def _contiguous(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return x if x.dtype == dtype and x.is_contiguous() else x.to(dtype).contiguous()


def rock_features_numpy(pos_val: torch.Tensor, pos_idx: Optional[torch.Tensor], good: Sequence[torch.Tensor],
                        rx: np.ndarray, ry: np.ndarray, n: int, remaining: torch.Tensor, dmax: int,
                        scale: float, prox: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The numpy path: ``(glob [M, 5 + d_max + 2], rock [M, k, 8])`` float64 (module docstring)."""
    pos_val = pos_val.to(torch.float64).numpy()
    M, cells, k = pos_val.shape[0], n * n, len(good)
    s = np.broadcast_to(np.arange(pos_val.shape[1]), pos_val.shape) if pos_idx is None else pos_idx.numpy()
    inside = s < cells
    ex = np.where(inside, pos_val * (s % n), 0.0).sum(1)
    ey = np.where(inside, pos_val * (s // n), 0.0).sum(1)
    pexit = np.where(inside, 0.0, pos_val).sum(1)
    g = np.stack([x[:, 1].to(torch.float64).numpy() for x in good], 1) if k else np.zeros((M, 0))
    rx, ry = np.asarray(rx, np.float64), np.asarray(ry, np.float64)
    dx = rx[None, :] - ex[:, None]
    dy = ry[None, :] - ey[:, None]
    d = np.abs(dx) + np.abs(dy)
    near = prox ** d
    rock = np.empty((M, k, PER_ROCK))
    rock[..., 0], rock[..., 1], rock[..., 2], rock[..., 3] = g, dx / scale, dy / scale, d / scale
    rock[..., 4], rock[..., 5], rock[..., 6], rock[..., 7] = d < 1e-3, (n - rx) / scale, near, g * near
    out = n - ex
    rem = np.clip(remaining.numpy(), 0, dmax)
    glob = np.zeros((M, glob_width(dmax)))
    glob[:, 0], glob[:, 1], glob[:, 2], glob[:, 3], glob[:, 4] = pexit, out / scale, prox ** out, n / scale, k / scale
    glob[:, 5] = rem / dmax
    glob[np.arange(M), 6 + rem] = 1.0
    return torch.from_numpy(glob), torch.from_numpy(rock)


def rock_features(pos_val: torch.Tensor, pos_idx: Optional[torch.Tensor], good: Sequence[torch.Tensor],
                  rx: np.ndarray, ry: np.ndarray, n: int, remaining: torch.Tensor, dmax: int, scale: float,
                  prox: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The features of ``M`` beliefs (module docstring), float64 ``(glob, rock)``: ``pos_val [M, Kp]`` (with
    ``pos_idx [M, Kp]``, or ``None`` for a dense marginal of ``n^2 + 1`` states), ``good``: per rock its
    marginal ``[M, 2]``, ``rx, ry [k]`` contiguous float64 cells, ``remaining [M]``. The compiled kernel where
    it loads (the arrays passed by their data pointers, no copy when they are contiguous float64 / int64, as
    the search's are), else :func:`rock_features_numpy`."""
    lib = load()
    if lib is None:
        return rock_features_numpy(pos_val, pos_idx, good, rx, ry, n, remaining, dmax, scale, prox)
    pos_val = _contiguous(pos_val, torch.float64)
    pos_idx = None if pos_idx is None else _contiguous(pos_idx, torch.int64)
    good = [_contiguous(g, torch.float64) for g in good]
    remaining = _contiguous(remaining, torch.int64)
    M, Kp, k = pos_val.shape[0], pos_val.shape[1], len(good)
    glob = torch.empty((M, glob_width(dmax)), dtype=torch.float64)
    rock = torch.empty((M, k, PER_ROCK), dtype=torch.float64)
    ptrs = (ctypes.c_void_p * max(k, 1))(*[g.data_ptr() for g in good])
    lib.rock_step_features(M, k, n, dmax, Kp, pos_val.data_ptr(), None if pos_idx is None else pos_idx.data_ptr(),
                           ptrs, rx.ctypes.data, ry.ctypes.data, remaining.data_ptr(), scale, prox, glob.data_ptr(),
                           rock.data_ptr())
    return glob, rock


#: the activations the compiled network knows (``LeafNet.activation`` -> the kernel's code)
_ACT = {"ReLU": 1, "SiLU": 2}


class LeafKernel:
    """A learned RockSample leaf (:class:`torchact.amortised.AmortisedLeaf` with :class:`RockStepFeatures
    <torchact.amortised.RockStepFeatures>` and a ``"sets"`` :class:`~torchact.amortised.LeafNet`) in one compiled
    call per batch of leaves (``leaf_values``): the features (as :func:`rock_features`), the network in float32
    as torch's (its weights transposed into float32 copies, refreshed whenever a parameter changed: torch's
    in-place version counters) and ``V = h(depth) * net``. Equal to the torch path to float32 rounding (tested
    to 1e-5). :meth:`of` gives ``None`` where it does not apply (another network, activation or model, no
    compiler, ``TORCHACT_FEATURE_KERNEL=0``): the caller keeps the torch path."""

    def __init__(self, featuriser, net, lib: ctypes.CDLL, scale: float, prox: float):
        self.f, self.net, self.lib, self.scale, self.prox = featuriser, net, lib, float(scale), float(prox)
        self.params = [p for p in net.parameters()] + [net.y_std, net.y_mean]
        self.key = None
        self.rx = np.ascontiguousarray(featuriser.rx.numpy(), np.float64)
        self.ry = np.ascontiguousarray(featuriser.ry.numpy(), np.float64)
        self.xy = (self.rx.ctypes.data, self.ry.ctypes.data)
        self.cap = 0
        # the network's layers in registers where their widths allow (16, 32, 64, 128; ReLU phi): the same bits
        # as the scalar loops (tests/test_feature_kernel.py), 2.0-3.1x faster per call (docs/performance.md
        # §16). False (or TORCHACT_NET_VECTOR=0): the scalar loops (read at each call, as the weights' versions are)
        self.vector = os.environ.get("TORCHACT_NET_VECTOR", "1") != "0"

    @classmethod
    def of(cls, featuriser, net, scale: float, prox: float) -> Optional["LeafKernel"]:
        if getattr(net, "kind", None) != "sets" or getattr(net, "activation", None) not in _ACT or \
                getattr(featuriser, "kind", None) != "rocksample-steps" or not featuriser.factorised or \
                net.per_rock != PER_ROCK or net.global_width != glob_width(featuriser.max_depth):
            return None
        lib = load()
        return None if lib is None else cls(featuriser, net, lib, scale, prox)

    def _key(self) -> tuple:
        """What the compiled call's arguments depend on: the parameters' in-place versions and the vector switch."""
        return tuple(p._version for p in self.params) + (bool(self.vector),)

    def _refresh(self) -> None:
        net = self.net
        layers = [m for m in net.phi if isinstance(m, torch.nn.Linear)] + \
            [m for m in net.rho if isinstance(m, torch.nn.Linear)]
        self.nphi = sum(isinstance(m, torch.nn.Linear) for m in net.phi)
        self.nrho = len(layers) - self.nphi
        with torch.no_grad():
            self.W = [m.weight.detach().to(torch.float32).t().contiguous() for m in layers]
            self.B = [m.bias.detach().to(torch.float32).contiguous() for m in layers]
        self.dims = np.array([m.out_features for m in layers], dtype=np.int64)
        self.Wp = (ctypes.c_void_p * len(layers))(*[w.data_ptr() for w in self.W])
        self.Bp = (ctypes.c_void_p * len(layers))(*[b.data_ptr() for b in self.B])
        self.rest = (self.nphi, self.nrho, self.dims.ctypes.data, self.Wp, self.Bp, _ACT[net.activation],
                     1 if net.pool == "mean+sum" else 0, int(self.vector), float(net.y_std), float(net.y_mean))
        self.key = self._key()

    def __call__(self, belief, depth: torch.Tensor, h: torch.Tensor) -> Optional[torch.Tensor]:
        """``V [M]`` float64 of the beliefs at ``depth`` (``h``: the horizon weights by depth, float64), or
        ``None`` for a belief of another shape (sparse rock marginals)."""
        f, k = self.f, self.f.k
        good = belief.val[1:1 + k]
        if any(i is not None for i in belief.idx[1:1 + k]) or any(g.shape[1] != 2 for g in good):
            return None
        if self.key != self._key():
            self._refresh()
        M = depth.numel()
        if M > self.cap:  # scratch for the features, grown as needed
            self.cap = max(M, 2 * self.cap)
            self.glob = torch.empty((self.cap, glob_width(f.max_depth)), dtype=torch.float64)
            self.rock = torch.empty((self.cap, k, PER_ROCK), dtype=torch.float64)
            self.remaining = torch.empty(self.cap, dtype=torch.int64)
        pos_val = _contiguous(belief.val[0], torch.float64)
        pos_idx = belief.idx[0]
        pos_idx = None if pos_idx is None else _contiguous(pos_idx, torch.int64)
        good = [_contiguous(g, torch.float64) for g in good]
        depth = _contiguous(depth, torch.int64)
        h = _contiguous(h, torch.float64)
        out = torch.empty(M, dtype=torch.float64)
        ptrs = (ctypes.c_void_p * max(k, 1))(*[g.data_ptr() for g in good])
        self.lib.leaf_values(M, k, f.n, f.max_depth, pos_val.shape[1], pos_val.data_ptr(),
                             None if pos_idx is None else pos_idx.data_ptr(), ptrs, *self.xy, depth.data_ptr(),
                             self.remaining.data_ptr(), self.scale, self.prox, self.glob.data_ptr(),
                             self.rock.data_ptr(), *self.rest, h.data_ptr(), out.data_ptr())
        return out
