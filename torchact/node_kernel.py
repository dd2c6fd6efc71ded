"""The fused node kernel of a gated model (issue 23, "a fused hot path"): everything the sophisticated search's
``expand`` computes per ``(node, action)`` before the tree's writes, in one call of a small C function.

It serves a model of the shape of RockSample's factorised model (``--model factorised``; not ``per-rock``, whose
sensors are tables on ``(gate, rock_i)``, nor the unfactorised joint):
factor 0 a *gate* (the rover's cell) with a deterministic transition ``B_0(g' | g, u)``, known in every
belief (one support entry); factors ``1..k`` dense *members* of one size ``S`` (the rocks) propagated together
by one stacked transition group on the parents ``(member, gate)``; every modality either a table on the gate
alone (the position) or a :class:`~torchact.model.GatedLikelihood` on ``(gate, member_1, .., member_k)``. Per
row, the C function computes

* the prediction ``x' = B(u) x`` (eq. 9, first line): the gate's one entry, each member's ``S`` entries;
* ``G1 = sum_m risk_m + ambiguity_m`` (eq. 8-9): ``o_m = A_m x`` on the marginals (the one member a context
  reads, or in a product context ``prod_j allow . x_j``), ``risk_m = o_m . (ln max(o_m, eps) - ln C_m)``,
  ``ambiguity_m = x . H_m``; a pre-action modality on the parent's belief, the others on the prediction;
* the outcome branches (:func:`torchact.efe.outcome_branches`' separable path): ``P(o_m | b, u)`` per observed
  modality, the joint outcomes as products (edge by edge, the last modality fastest), the most probable kept
  until their mass is ``>= 1 - threshold`` (:func:`torchact.efe.kept_by_mass`) and renormalised, and each
  child's posterior (eq. 5): Bayes on the member the observed gated modality's context reads, every other
  factor the prediction.

The numbers are the numpy path's up to the order of the float operations (a sum over an edge's outcomes in
one running sum instead of a cumulative sum over the batch, ``log`` from libm): ``tests/test_node_kernel.py``
holds them equal to 1e-12 on every belief of real trees. Where the kernel does not apply (another model
shape, an uncertain gate in some row, no C compiler: :data:`REASON`) :func:`for_model` / :meth:`NodeKernel.expand`
return ``None`` and the numpy path is used. ``TORCHACT_NODE_KERNEL=0`` turns it off.
"""
from __future__ import annotations

import ctypes
import os
from typing import Optional

import numpy as np
import torch

from .ckernel import load_once, pointer
from .model import LN_FLOOR_OUTCOME, Belief, GenerativeModel

__all__ = ["NodeKernel", "TreeWalk", "for_model", "walk_for", "load", "REASON", "SOURCE", "MERGE_DECIMALS",
           "WALK_FIELDS"]

#: decimals to which posteriors are rounded before children of one edge are compared (the C source's 1e12;
#: :data:`torchact.sophisticated.MERGE_DECIMALS` is this number)
MERGE_DECIMALS = 12

SOURCE = r"""
#include <stdint.h>
#include <math.h>
#include <string.h>

/* per modality m, ints (NI of them) at mi + NI m: kind (0: a table on the gate, 1: gated), pre (pre-action),
   observed, O (outcomes), ambiguous, up (1 or U: action-dependent), R (kind 0: entries per column), hit, miss,
   has_product; pointers (NP) at mp + NP m: kind 0: index [up, G, R], prob [up, G, R], H [up, G], lnC [O];
   kind 1: local [up, G, O, S], select [up, G], H [up, G, S], lnC [O], product [up, G] (uint8), allow [up, G, S] */
enum { NI = 10, NP = 6 };

/* one modality's o = A x [O] (eq. 9) and x . H (eq. 8) at gate (g, gv) and members X [k, S]; for an observed
   gated modality also w [O, S] (the joint of the outcome and the member read) and that member (*sel) */
static double outcome(const int64_t *I, void *const *P, int64_t u, int64_t G, int64_t S, int64_t k,
                      int64_t g, double gv, const double *X, double *o, double *w, int64_t *sel)
{
    int64_t O = I[3], up = I[5] > 1 ? u : 0;
    for (int64_t c = 0; c < O; c++) o[c] = 0.0;
    double amb = 0.0;
    if (I[0] == 0) {
        int64_t R = I[6];
        const int64_t *idx = (const int64_t *)P[0] + (up * G + g) * R;
        const double *pr = (const double *)P[1] + (up * G + g) * R;
        for (int64_t r = 0; r < R; r++) o[idx[r]] += gv * pr[r];
        if (I[4]) amb = gv * ((const double *)P[2])[up * G + g];
        *sel = -1;
        return amb;
    }
    int64_t ctx = up * G + g;
    int64_t s_ = ((const int64_t *)P[1])[ctx];
    *sel = s_;
    if (I[9] && ((const uint8_t *)P[4])[ctx]) {            /* product context: P(hit) = prod_j allow . x_j */
        const double *al = (const double *)P[5] + ctx * S;
        double hit = 1.0;
        for (int64_t j = 0; j < k; j++) {
            double a = 0.0;
            for (int64_t s = 0; s < S; s++) a += X[j * S + s] * al[s];
            hit *= a;
        }
        o[I[7]] = gv * hit;
        o[I[8]] = gv * (1 - hit);
        *sel = -1;
        return 0.0;                                          /* H = 0 in product contexts */
    }
    const double *xs = X + (s_ >= 0 ? s_ : 0) * S;
    const double *L = (const double *)P[0] + ctx * O * S;
    for (int64_t c = 0; c < O; c++) {
        double a = 0.0;
        for (int64_t s = 0; s < S; s++) {
            double ws = gv * L[c * S + s] * xs[s];
            if (w) w[c * S + s] = ws;
            a += L[c * S + s] * xs[s];
        }
        o[c] = gv * a;
    }
    if (I[4]) {
        const double *H = (const double *)P[2] + ctx * S;
        double a = 0.0;
        for (int64_t s = 0; s < S; s++) a += H[s] * xs[s];
        amb = gv * a;
    }
    return amb;
}

/* M edges (parents[i], action u[i]), the parents' beliefs read from a store: the gate's entries gv_store / gi_store
   [N, W] (one of them non-zero), member j's marginals mem[j] [N, S]. Writes the prediction (gate_out, gval_out,
   Xp [M, k, S]), G1 [M], and the kept outcome children, edge by edge in increasing joint-outcome order: count [M],
   dropped [M], crow [C], cprob [C], cout [C, n_obs], cX [C, k, S] (the child's members), X [M, k, S] (the
   parents' members). Returns the number of children; -1 when more than cap would be written, -2 when a parent's
   gate has more than one non-zero entry (nothing is then valid: the caller takes the numpy path). */
int64_t gk_expand(int64_t M, int64_t k, int64_t S, int64_t G, int64_t n_mod, const int64_t *mi, void *const *mp,
                  const int64_t *bg_index, const double *bg_prob, int64_t bg_up,
                  const int64_t *bm_index, const double *bm_prob, int64_t bm_up, int64_t bm_R,
                  const int64_t *parents, const double *gv_store, const int64_t *gi_store, int64_t W,
                  void *const *mem, const int64_t *u,
                  double eps, double threshold, int64_t cap, int64_t max_o, int64_t max_e, int64_t merge,
                  int64_t *gate_out, double *gval_out, double *Xp, double *G1, int64_t *count, double *dropped,
                  int64_t *crow, double *cprob, int64_t *cout, double *cX, double *X,
                  double *o, double *pm, double *w, int64_t *nz, int64_t *ord, double *P_e, int64_t *code_e)
{
    int64_t n_obs = 0, C = 0;
    for (int64_t m = 0; m < n_mod; m++) n_obs += mi[NI * m + 2] != 0;
    for (int64_t i = 0; i < M; i++) {
        int64_t pi = parents[i], g = -1, found = 0;
        double gvi = 0.0;
        for (int64_t e = 0; e < W; e++) {
            double v = gv_store[pi * W + e];
            if (v != 0.0) { g = gi_store[pi * W + e]; gvi = v; found++; }
        }
        if (found != 1 || g < 0 || g >= G) return -2;
        for (int64_t j = 0; j < k; j++)
            memcpy(X + (i * k + j) * S, (const double *)mem[j] + pi * S, (size_t)S * sizeof(double));
    }
    for (int64_t i = 0; i < M; i++) {
        int64_t ui = u[i], pi = parents[i], g = -1;
        double gvi = 0.0;
        for (int64_t e = 0; e < W; e++)
            if (gv_store[pi * W + e] != 0.0) { g = gi_store[pi * W + e]; gvi = gv_store[pi * W + e]; }
        int64_t bu = bg_up > 1 ? ui : 0;
        int64_t g2 = bg_index[bu * G + g];
        double gv2 = gvi * bg_prob[bu * G + g];
        gate_out[i] = g2;
        gval_out[i] = gv2;
        const double *x = X + i * k * S;
        double *xp = Xp + i * k * S;
        int64_t mu = bm_up > 1 ? ui : 0;
        for (int64_t j = 0; j < k; j++) {
            double *y = xp + j * S;
            for (int64_t s = 0; s < S; s++) y[s] = 0.0;
            for (int64_t s = 0; s < S; s++) {
                double jv = x[j * S + s] * gvi;
                int64_t col = ((j * bm_up + mu) * S * G + s * G + g) * bm_R;
                for (int64_t r = 0; r < bm_R; r++) y[bm_index[col + r]] += jv * bm_prob[col + r];
            }
        }
        /* G1: risk and ambiguity summed over the modalities (eq. 8), each on the parent (pre-action) or x' */
        double risk = 0.0, amb = 0.0;
        int64_t ob = 0;
        for (int64_t m = 0; m < n_mod; m++) {
            const int64_t *I = mi + NI * m;
            void *const *Pm = mp + NP * m;
            int64_t pre = I[1], O = I[3], sel;
            double a = outcome(I, Pm, ui, G, S, k, pre ? g : g2, pre ? gvi : gv2, pre ? x : xp, o,
                               (I[2] && I[0] == 1) ? w + ob * max_o * S : NULL, &sel);
            const double *lnC = (const double *)Pm[3];
            double r = 0.0;
            for (int64_t c = 0; c < O; c++) r += o[c] * (log(o[c] > eps ? o[c] : eps) - lnC[c]);
            risk += r;
            amb += a;
            if (I[2]) {                                   /* observed: P(o_m | b, u) (the same o) */
                for (int64_t c = 0; c < O; c++) pm[ob * max_o + c] = o[c];
                nz[ob] = sel;                             /* the member its posterior updates (-1: none) */
                ob++;
            }
        }
        G1[i] = risk + amb;
        /* the joint outcomes with P > 0, last modality fastest */
        int64_t E = 0, digit[64], mods[64];
        ob = 0;
        for (int64_t m = 0; m < n_mod; m++) if (mi[NI * m + 2]) mods[ob++] = m;
        for (int64_t j = 0; j < n_obs; j++) digit[j] = 0;
        for (;;) {
            double p = 1.0;
            int64_t ok = 1;
            for (int64_t j = 0; j < n_obs; j++) {
                double q = pm[j * max_o + digit[j]];
                if (!(q > 0)) { ok = 0; break; }
                p *= q;
            }
            if (ok) {
                if (E >= max_e) return -1;
                P_e[E] = p;
                for (int64_t j = 0; j < n_obs; j++) code_e[E * n_obs + j] = digit[j];
                E++;
            }
            int64_t j = n_obs - 1;
            while (j >= 0) {
                if (++digit[j] < mi[NI * mods[j] + 3]) break;
                digit[j] = 0;
                j--;
            }
            if (j < 0) break;
        }
        /* keep by mass: descending P (ties in outcome order), each kept while the mass before it < (1 - t) total */
        double total = 0.0;
        for (int64_t e = 0; e < E; e++) { total += P_e[e]; ord[e] = e; }
        for (int64_t a = 1; a < E; a++) {                 /* a stable insertion sort: E is a few */
            int64_t v = ord[a], b = a - 1;
            while (b >= 0 && P_e[ord[b]] < P_e[v]) { ord[b + 1] = ord[b]; b--; }
            ord[b + 1] = v;
        }
        double before = 0.0;
        for (int64_t e = 0; e < E; e++) {
            int64_t v = ord[e];
            nz[n_obs + v] = before < (1.0 - threshold) * total;
            before += P_e[v];
        }
        double kept = 0.0;
        int64_t nk = 0;
        for (int64_t e = 0; e < E; e++) if (nz[n_obs + e]) { kept += P_e[e]; nk++; }
        if (C + nk > cap) return -1;
        int64_t C0 = C;
        double dr = (total - kept) / total;
        dropped[i] = dr > 0 ? dr : 0.0;
        count[i] = nk;
        for (int64_t e = 0; e < E; e++) {
            if (!nz[n_obs + e]) continue;
            crow[C] = i;
            cprob[C] = P_e[e] / kept;
            double *cx = cX + C * k * S;
            memcpy(cx, xp, (size_t)(k * S) * sizeof(double));
            for (int64_t j = 0; j < n_obs; j++) {
                int64_t c = code_e[e * n_obs + j];
                cout[C * n_obs + j] = c;
                int64_t m = mods[j], sel = nz[j];
                if (mi[NI * m] == 1 && sel >= 0) {         /* Bayes on the member the context read (eq. 5) */
                    const double *wj = w + j * max_o * S + c * S;
                    double z = 0.0;
                    for (int64_t s = 0; s < S; s++) z += wj[s];
                    z = z > 1e-300 ? z : 1e-300;
                    for (int64_t s = 0; s < S; s++) cx[sel * S + s] = wj[s] / z;
                }
            }
            C++;
        }
        if (merge && C - C0 > 1) {      /* children with equal posteriors (to 12 decimals) are the first, summed */
            int64_t kept_n = 1;
            for (int64_t c = C0 + 1; c < C; c++) {
                const double *xc = cX + c * k * S;
                int64_t into = -1;
                for (int64_t d = C0; d < C0 + kept_n && into < 0; d++) {
                    const double *xd = cX + d * k * S;
                    int64_t eq = 1;
                    for (int64_t e = 0; e < k * S && eq; e++)
                        eq = rint(xc[e] * 1e12) / 1e12 == rint(xd[e] * 1e12) / 1e12;
                    if (eq) into = d;
                }
                if (into >= 0) { cprob[into] += cprob[c]; continue; }
                int64_t d = C0 + kept_n++;
                if (d != c) {
                    crow[d] = crow[c];
                    cprob[d] = cprob[c];
                    memcpy(cout + d * n_obs, cout + c * n_obs, (size_t)n_obs * sizeof(int64_t));
                    memcpy(cX + d * k * S, xc, (size_t)(k * S) * sizeof(double));
                }
            }
            C = C0 + kept_n;
            count[i] = kept_n;
        }
    }
    return C;
}

/* The kernel's edges and children (its output buffers after gk_expand: M edges, C children) written into the
   sophisticated search's tree at edges e0.. and nodes n0.. (the capacity grown before): per edge e_node,
   e_action, G1, n_child, child_start (contiguous children), dropped, e_visits = 1, edge[parent, action] and
   n_edges[parent] + 1; per child parent_edge, depth (the parent's + 1), prob, outcome [n_obs], the gate's entry
   in its sparse store (value and index in column 0, the padding's values zeroed) and each member's S entries.
   E[f] in the order of COMMIT_FIELDS (torchact/node_kernel.py). */
void gk_commit(int64_t M, int64_t C, int64_t k, int64_t S, int64_t n_obs, int64_t U, int64_t e0, int64_t n0,
               const int64_t *parents, const int64_t *acts, const int64_t *gate_out, const double *gval_out,
               const double *G1o, const int64_t *count, const double *dropo, const int64_t *crow, const double *cprob,
               const int64_t *cout, const double *cX, void *const *E, double *gv_store, int64_t *gi_store, int64_t W,
               void *const *mem)
{
    int64_t *e_node = (int64_t *)E[0], *e_action = (int64_t *)E[1], *n_child = (int64_t *)E[3];
    int64_t *child_start = (int64_t *)E[4], *edge = (int64_t *)E[7], *n_edges = (int64_t *)E[8];
    int64_t *parent_edge = (int64_t *)E[9], *depth = (int64_t *)E[10], *outcome = (int64_t *)E[12];
    double *G1 = (double *)E[2], *dropped = (double *)E[5], *e_visits = (double *)E[6], *prob = (double *)E[11];
    int64_t off = 0;
    for (int64_t i = 0; i < M; i++) {
        int64_t e = e0 + i;
        e_node[e] = parents[i]; e_action[e] = acts[i]; G1[e] = G1o[i];
        n_child[e] = count[i]; child_start[e] = n0 + off; off += count[i];
        dropped[e] = dropo[i]; e_visits[e] = 1.0;
        edge[parents[i] * U + acts[i]] = e;
        n_edges[parents[i]] += 1;
    }
    for (int64_t c = 0; c < C; c++) {
        int64_t v = n0 + c, i = crow[c];
        parent_edge[v] = e0 + i;
        depth[v] = depth[parents[i]] + 1;
        prob[v] = cprob[c];
        for (int64_t j = 0; j < n_obs; j++) outcome[v * n_obs + j] = cout[c * n_obs + j];
        gv_store[v * W] = gval_out[i];
        gi_store[v * W] = gate_out[i];
        for (int64_t w = 1; w < W; w++) gv_store[v * W + w] = 0.0;
        for (int64_t j = 0; j < k; j++)
            memcpy((double *)mem[j] + v * S, cX + (c * k + j) * S, (size_t)S * sizeof(double));
    }
}

/* ---- best-first's per-iteration bookkeeping (torchact.sophisticated._Search.descend / backup) -------------
   The tree's fields, F[f] in the order of WALK_FIELDS (torchact/node_kernel.py): */
enum { T_TERMINAL, T_SOLVED, T_N_EDGES, T_N_ALLOWED, T_EDGE, T_Q, T_E_VISITS, T_E_SOLVED, T_START, T_N_CHILD,
       T_PROB, T_VISITS, T_LNEH, T_E_NODE, T_G1, T_PARENT_EDGE, T_DEPTH, T_V, T_V0 };
#define FU8(f) ((uint8_t *)F[f])
#define FI64(f) ((int64_t *)F[f])
#define FDBL(f) ((double *)F[f])

/* numpy's pairwise sum of n doubles (its add.reduce over a contiguous row): the same bits */
static double np_sum(const double *a, int64_t n)
{
    if (n < 8) {
        double r = 0.0;
        for (int64_t i = 0; i < n; i++) r += a[i];
        return r;
    }
    if (n <= 128) {
        double r[8];
        int64_t i;
        for (int64_t j = 0; j < 8; j++) r[j] = a[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int64_t j = 0; j < 8; j++) r[j] += a[i + j];
        double s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) s += a[i];
        return s;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return np_sum(a, n2) + np_sum(a + n2, n - n2);
}

/* np.add.reduceat's sum of one segment of the products p[i] V[i]: the first, plus numpy's pairwise sum of the
   rest (np_sum's blocks, the products formed as numpy forms them) */
static double pv_sum(const double *p, const double *V, int64_t n)
{
    if (n < 8) {
        double r = 0.0;
        for (int64_t i = 0; i < n; i++) r += p[i] * V[i];
        return r;
    }
    if (n <= 128) {
        double r[8];
        int64_t i;
        for (int64_t j = 0; j < 8; j++) r[j] = p[j] * V[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int64_t j = 0; j < 8; j++) r[j] += p[i + j] * V[i + j];
        double s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) s += p[i] * V[i];
        return s;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return pv_sum(p, V, n2) + pv_sum(p + n2, V + n2, n - n2);
}

static double segment_sum(const double *p, const double *V, int64_t n)
{
    return n > 0 ? p[0] * V[0] + pv_sum(p + 1, V + 1, n - 1) : 0.0;
}

/* k walkers descend from the root (node 0) on softmax(kappa ln E(v') - gamma Q + ln E_h [+ ln E]) + Gumbel
   noise[level, walker] among the unsolved edges (eq. 5, second line; action_selection.selection_logits), a
   node with an unexpanded action (within the widening, widen > 0) stopping its walker; at an edge the walker
   takes the unsolved child with the largest P(o) / (1 + N), the r-th walker at one edge the r-th of that order.
   Then every node and edge passed gets one visit, and each stopped walker its node's r-th unused action by
   ln E_h + noise[levels - 1, slot] (search_base.expansion_actions, expand="one"): the descent reads levels
   0 .. levels - 2 (search_base.gumbel_rows). Writes exp_nodes [k]
   (*n_exp of them, in the order numpy's descent gives) and (parents, acts) [k]; returns how many pairs, or -1
   when a walker would pass the noise's levels. Scratch: cur, live, e_of [k], pn, pe [levels * k], lg [U]. */
int64_t bf_descend(int64_t k, int64_t U, int64_t levels, void *const *F, const double *noise, const double *lnE,
                   double kappa, double gamma, double widen, int64_t *exp_nodes, int64_t *n_exp, int64_t *parents,
                   int64_t *acts, int64_t *cur, int64_t *live, int64_t *e_of, int64_t *pn, int64_t *pe, double *lg,
                   double *ex)
{
    const uint8_t *terminal = FU8(T_TERMINAL), *solved = FU8(T_SOLVED), *e_solved = FU8(T_E_SOLVED);
    const int64_t *n_edges = FI64(T_N_EDGES), *n_allowed = FI64(T_N_ALLOWED), *edge = FI64(T_EDGE);
    const int64_t *start = FI64(T_START), *n_child = FI64(T_N_CHILD);
    const double *Q = FDBL(T_Q), *prob = FDBL(T_PROB), *lnEh = FDBL(T_LNEH);
    double *visits = FDBL(T_VISITS), *e_visits = FDBL(T_E_VISITS);
    int64_t nl = k, npn = 0, npe = 0, ne = 0;
    for (int64_t i = 0; i < k; i++) { live[i] = i; cur[i] = 0; }
    for (int64_t level = 0; nl > 0; level++) {
        int64_t m = 0;
        for (int64_t j = 0; j < nl; j++) {              /* only a solved root can stop a walker here */
            int64_t v = cur[live[j]];
            if (!(terminal[v] | solved[v])) live[m++] = live[j];
        }
        nl = m;
        m = 0;
        for (int64_t j = 0; j < nl; j++) {
            int64_t v = cur[live[j]];
            pn[npn++] = v;
            int64_t can = n_edges[v] < n_allowed[v];    /* unexpanded actions first */
            if (widen != 0.0) {                         /* progressive widening, unless every edge is solved */
                int64_t all_solved = 1;
                for (int64_t a = 0; a < U; a++) {
                    int64_t e = edge[v * U + a];
                    if (e != -1 && !e_solved[e]) all_solved = 0;
                }
                int64_t room = (double)n_edges[v] < 1 + floor(widen * sqrt(visits[v]));
                can = can && (room || all_solved);
            }
            if (can) exp_nodes[ne++] = v;
            else live[m++] = live[j];
        }
        nl = m;
        if (!nl) break;
        if (level >= levels - 1) return -1;          /* the last level is the expansion's */
        for (int64_t j = 0; j < nl; j++) {
            int64_t w = live[j], v = cur[w];
            const int64_t *ed = edge + v * U;
            const double *nz = noise + (level * k + w) * U;
            /* selection_logits: (-gamma Q + ln E_h) + kappa ln E(v') [+ ln E], -inf where no unsolved edge */
            double amax = -INFINITY;
            for (int64_t a = 0; a < U; a++) {
                int64_t e = ed[a];
                int64_t has = e != -1 && !e_solved[e < 0 ? 0 : e];
                lg[a] = has ? -0.5 * log(e_visits[e]) : -INFINITY;
                if (lg[a] > amax) amax = lg[a];
            }
            for (int64_t a = 0; a < U; a++) ex[a] = exp(lg[a] - amax);
            double lse = log(np_sum(ex, U));
            int64_t best = 0;
            double top = -INFINITY;
            for (int64_t a = 0; a < U; a++) {
                int64_t e = ed[a];
                int64_t has = e != -1 && !e_solved[e < 0 ? 0 : e];
                double x = -INFINITY;
                if (has) {
                    x = -gamma * Q[e] + lnEh[v * U + a];
                    if (kappa != 0.0) x = x + kappa * (lg[a] - amax - lse);
                    if (lnE) x = x + lnE[a];
                }
                x = x + nz[a];
                if (a == 0 || x > top) { top = x; best = a; }   /* np.argmax: the first maximum */
            }
            if (ed[best] < 0) return -2;                /* no edge to take: a node with no allowed action */
            e_of[j] = ed[best];
            pe[npe++] = ed[best];
        }
        for (int64_t j = 0; j < nl; j++) {
            int64_t w = live[j], e = e_of[j], rank = 0;
            for (int64_t i = 0; i < j; i++) rank += e_of[i] == e;
            int64_t s = start[e], n = n_child[e], nv = 0;
            for (int64_t c = 0; c < n; c++) nv += !solved[s + c];
            rank %= nv > 0 ? nv : 1;
            int64_t pick = 0;                           /* the rank-th by descending score, ties in order */
            if (nv > 0)
                for (int64_t c = 0; c < n; c++) {
                    if (solved[s + c]) continue;
                    double sc = prob[s + c] / (1.0 + visits[s + c]);
                    int64_t pos = 0;
                    for (int64_t d = 0; d < n; d++) {
                        if (solved[s + d] || d == c) continue;
                        double sd = prob[s + d] / (1.0 + visits[s + d]);
                        pos += -sd < -sc || (-sd == -sc && d < c);
                    }
                    if (pos == rank) { pick = c; break; }
                }
            cur[w] = s + pick;
        }
    }
    for (int64_t i = 0; i < npn; i++) visits[pn[i]] += 1.0;
    for (int64_t i = 0; i < npe; i++) e_visits[pe[i]] += 1.0;
    *n_exp = ne;
    /* expansion_actions(exp_nodes, ..., noise[-1], "one"): the unique nodes in increasing order (their slot
       reads the noise's last level), each walker its node's rank-th unused action by descending score */
    const double *last = noise + (levels - 1) * k * U;
    int64_t np_ = 0;
    for (int64_t i = 0; i < ne; i++) {
        int64_t v = exp_nodes[i], slot = 0, rank = 0;
        for (int64_t j = 0; j < ne; j++) {
            if (exp_nodes[j] < v) {                     /* count the distinct smaller nodes */
                int64_t dup = 0;
                for (int64_t h = 0; h < j && !dup; h++) dup = exp_nodes[h] == exp_nodes[j];
                slot += !dup;
            }
        }
        for (int64_t j = 0; j < i; j++) rank += exp_nodes[j] == v;
        const int64_t *ed = edge + v * U;
        const double *lh = lnEh + v * U, *nz = last + slot * U;
        int64_t nu = 0;
        for (int64_t a = 0; a < U; a++) {
            int64_t un = ed[a] == -1 && lh[a] > -INFINITY;
            lg[a] = un ? lh[a] + nz[a] : -INFINITY;
            nu += un;
        }
        if (rank >= nu) continue;                       /* a walker left without an action is dropped */
        for (int64_t a = 0; a < U; a++) {
            if (!(ed[a] == -1 && lh[a] > -INFINITY)) continue;
            int64_t pos = 0;
            for (int64_t b = 0; b < U; b++) {
                if (b == a || !(ed[b] == -1 && lh[b] > -INFINITY)) continue;
                pos += -lg[b] < -lg[a] || (-lg[b] == -lg[a] && b < a);
            }
            if (pos == rank) { parents[np_] = v; acts[np_] = a; np_++; break; }
        }
    }
    return np_;
}

/* best-first's incremental backup (value "min") of the edges new[0..n_new): per depth, the deepest first,
   Q = G1 + delta sum_o P(o) V(child) of the pending edges (their children contiguous), then V(b) = min_a Q(b, a)
   of their parents (V0 when none is expanded), solved = fully expanded and every edge solved, e_solved = every
   child solved, and the parents' own edges pending one level up. head [D + 1], next [E], nodes [N] and the
   marks emark [E], nmark [N] are scratch (the marks zero on entry, zeroed again on return). Returns 0, or -1
   when a depth passes D. */
int64_t bf_backup(int64_t n_new, const int64_t *fresh, int64_t U, int64_t D, void *const *F, double delta,
                  int64_t *head, int64_t *next, int64_t *nodes, uint8_t *emark, uint8_t *nmark)
{
    const int64_t *e_node = FI64(T_E_NODE), *start = FI64(T_START), *n_child = FI64(T_N_CHILD);
    const int64_t *parent_edge = FI64(T_PARENT_EDGE), *depth = FI64(T_DEPTH), *edge = FI64(T_EDGE);
    const int64_t *n_edges = FI64(T_N_EDGES), *n_allowed = FI64(T_N_ALLOWED);
    const double *G1 = FDBL(T_G1), *prob = FDBL(T_PROB), *V0 = FDBL(T_V0);
    double *Q = FDBL(T_Q), *V = FDBL(T_V);
    uint8_t *e_solved = FU8(T_E_SOLVED), *solved = FU8(T_SOLVED);
    for (int64_t d = 0; d <= D; d++) head[d] = -1;
    int64_t top = -1;
    for (int64_t i = 0; i < n_new; i++) {
        int64_t e = fresh[i], d = depth[e_node[e]];
        if (emark[e]) continue;
        if (d < 0 || d > D) return -1;
        emark[e] = 1; next[e] = head[d]; head[d] = e;
        if (d > top) top = d;
    }
    for (int64_t d = top; d >= 0; d--) {
        int64_t nn = 0;
        for (int64_t e = head[d]; e >= 0; e = next[e]) {
            int64_t s = start[e], n = n_child[e];
            double acc = segment_sum(prob + s, V + s, n);  /* np.add.reduceat's order */
            uint8_t ok = 1;
            for (int64_t c = 0; c < n; c++) ok &= solved[s + c];
            Q[e] = G1[e] + delta * acc;
            e_solved[e] = ok;
            int64_t v = e_node[e];
            if (!nmark[v]) { nmark[v] = 1; nodes[nn++] = v; }
        }
        for (int64_t e = head[d]; e >= 0; e = next[e]) emark[e] = 0;
        for (int64_t i = 0; i < nn; i++) {
            int64_t v = nodes[i];
            nmark[v] = 0;
            const int64_t *ed = edge + v * U;
            double q = INFINITY;
            int64_t any = 0;
            uint8_t all = 1;
            for (int64_t a = 0; a < U; a++) {
                int64_t e = ed[a];
                if (e == -1) continue;
                any = 1;
                if (Q[e] < q) q = Q[e];
                all &= e_solved[e];
            }
            V[v] = any ? q : V0[v];
            solved[v] = (n_edges[v] >= n_allowed[v]) && all;
            int64_t p = parent_edge[v];
            if (p >= 0 && !emark[p]) {
                int64_t dp = depth[e_node[p]];
                if (dp != d - 1) return -1;
                emark[p] = 1; next[p] = head[dp]; head[dp] = p;
            }
        }
    }
    return 0;
}

/* The values of the C children just committed (nodes n0..) and of their M edges (e0..), for a leaf rule known
   without an evaluation (sophisticated._Search.child_values + edge_values: leaf "horizon", V0 = floor h[d], or
   "zero"): a child at d_max, or on absorbing states of some factor (sum over its store's entries of
   x * absorbing >= 1 - tol, at most 4 terms: numpy's order), is terminal and solved with V0 = L0 = 0; the others
   leaves with L0 = min(0, V0). Absorbing "terminal" (cont = 0): rate 0 on absorbing beliefs. "continue"
   (cont = 1): the absorbing children's offsets go to absorbed [R] and their count is returned; their values
   (min_a G1 repeated to the horizon) are the caller's, and then gk_edges. With none, gk_edges is done here.
   T[f] in the order of VALUE_FIELDS. */
static void edges_from_children(int64_t M, int64_t e0, double delta, void *const *T)
{
    const int64_t *child_start = (const int64_t *)T[12], *n_child = (const int64_t *)T[13];
    const uint8_t *terminal = (const uint8_t *)T[1];
    const double *V0 = (const double *)T[3], *L0 = (const double *)T[5];
    const double *G1 = (const double *)T[8], *prob = (const double *)T[14];
    double *Q = (double *)T[9], *QL = (double *)T[10];
    uint8_t *e_solved = (uint8_t *)T[11];
    for (int64_t i = 0; i < M; i++) {      /* Q = G1 + delta sum_o P(o) V0, QL with L0: np.add.reduceat's order */
        int64_t e = e0 + i, s = child_start[e], n = n_child[e];
        uint8_t ok = 1;
        for (int64_t c = 0; c < n; c++) ok &= terminal[s + c];
        Q[e] = G1[e] + delta * segment_sum(prob + s, V0 + s, n);
        QL[e] = G1[e] + delta * segment_sum(prob + s, L0 + s, n);
        e_solved[e] = ok;
    }
}

void gk_edges(int64_t M, int64_t e0, double delta, void *const *T) { edges_from_children(M, e0, delta, T); }

int64_t gk_values(int64_t M, int64_t R, int64_t e0, int64_t n0, int64_t dmax, const double *h, double floor_,
                  int64_t horizon, double delta, double tol, int64_t nf, void *const *mask, void *const *val,
                  void *const *idx, const int64_t *width, void *const *T, int64_t cont, int64_t *absorbed_out)
{
    const int64_t *depth = (const int64_t *)T[0];
    uint8_t *terminal = (uint8_t *)T[1], *solved = (uint8_t *)T[2];
    double *V0 = (double *)T[3], *V = (double *)T[4], *L0 = (double *)T[5], *L = (double *)T[6];
    double *rate = (double *)T[7];
    int64_t na = 0;
    for (int64_t c = 0; c < R; c++) {
        int64_t v = n0 + c, d = depth[v];
        int64_t at_h = d >= dmax, absorbed = 0;
        for (int64_t f = 0; f < nf && !at_h; f++) {
            if (!mask[f]) continue;
            const uint8_t *mk = (const uint8_t *)mask[f];
            const double *x = (const double *)val[f] + v * width[f];
            const int64_t *ix = idx[f] ? (const int64_t *)idx[f] + v * width[f] : NULL;
            double on = 0.0;
            for (int64_t j = 0; j < width[f]; j++) on += x[j] * (mk[ix ? ix[j] : j] ? 1.0 : 0.0);
            if (on >= 1 - tol) absorbed = 1;
        }
        int64_t leaf = !(at_h || absorbed);
        double v0 = 0.0, l0 = 0.0;
        if (absorbed) {
            if (cont) absorbed_out[na++] = c;
            else rate[v] = 0.0;
        }
        if (leaf) {
            v0 = horizon ? floor_ * h[d < dmax ? d : dmax] : 0.0;
            l0 = (0.0 < v0) ? 0.0 : v0;                  /* np.minimum(0.0, V0) */
        }
        terminal[v] = solved[v] = !leaf;
        V0[v] = V[v] = v0;
        L0[v] = L[v] = l0;
    }
    if (!na) edges_from_children(M, e0, delta, T);
    return na;
}
"""

#: why :func:`load` returned ``None`` (empty while it has not, or when it loaded)
REASON = ""
_LIB: Optional[ctypes.CDLL] = None
_TRIED = False
_i64, _dbl, _ptr = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
NI, NP = 10, 6


def _setup(lib: ctypes.CDLL) -> None:
    f = lib.gk_expand
    f.restype = _i64
    f.argtypes = ([_i64] * 5 + [_ptr, _ptr] + [_ptr, _ptr, _i64] + [_ptr, _ptr, _i64, _i64] + [_ptr] * 3 + [_i64]
                  + [_ptr] * 2 + [_dbl, _dbl, _i64, _i64, _i64, _i64] + [_ptr] * 18)
    f = lib.gk_commit
    f.restype = None
    f.argtypes = [_i64] * 8 + [_ptr] * 12 + [_ptr, _ptr, _i64, _ptr]
    f = lib.gk_values
    f.restype = _i64
    f.argtypes = [_i64] * 5 + [_ptr, _dbl, _i64, _dbl, _dbl, _i64] + [_ptr] * 5 + [_i64, _ptr]
    f = lib.gk_edges
    f.restype = None
    f.argtypes = [_i64, _i64, _dbl, _ptr]
    f = lib.bf_descend
    f.restype = _i64
    f.argtypes = [_i64] * 3 + [_ptr] * 3 + [_dbl] * 3 + [_ptr] * 11
    f = lib.bf_backup
    f.restype = _i64
    f.argtypes = [_i64, _ptr, _i64, _i64, _ptr, _dbl] + [_ptr] * 5


def load() -> Optional[ctypes.CDLL]:
    """The compiled node kernel (built on first use, then cached: :func:`torchact.ckernel.load_once`), or
    ``None`` with :data:`REASON` set."""
    return load_once(globals(), "gated_node", SOURCE, _setup, "the compiled node kernel")


def _shape(model: GenerativeModel) -> Optional[str]:
    """Why ``model`` is not of the kernel's shape (module docstring), or ``None`` when it is."""
    F = len(model.sizes)
    if F < 2 or model.dtype != torch.float64:
        return "fewer than two factors, or not float64"
    G, S = model.sizes[0], model.sizes[1]
    members = list(range(1, F))
    if any(model.sizes[f] != S or not model.dense[f] for f in members):
        return "the members are not dense factors of one size"
    b0 = model.B[0]
    if b0.parents != (0,) or b0.table.index.shape[2] != 1:
        return "the gate's transition is not deterministic on the gate alone"
    groups = [g for g in model.transition_groups if g.members != [0]]
    if len(groups) != 1 or list(groups[0].members) != members or groups[0].index is None:
        return "the members are not one stacked transition group"
    if any(model.B[f].parents != (f, 0) for f in members):
        return "a member's transition does not read (member, gate)"
    for m, cond in enumerate(model.A):
        if cond.gated is not None:
            gt = cond.gated
            if cond.parents != tuple(range(F)) or gt.gate_size != G or gt.member_size != S:
                return f"modality {m} is gated on other parents"
        elif cond.parents != (0,):
            return f"modality {m} reads more than the gate"
    if len(model.A) > 64:
        return "too many modalities"
    return None


class NodeKernel:
    """The compiled node kernel bound to one model (its tables as contiguous numpy arrays, held once)."""

    def __init__(self, model: GenerativeModel, lib: ctypes.CDLL):
        self.model, self.lib = model, lib
        c = np.ascontiguousarray
        F = len(model.sizes)
        self.k, self.S, self.G = F - 1, model.sizes[1], model.sizes[0]
        t0 = model.B[0].table
        self.bg = (c(t0.index.numpy(), np.int64), c(t0.prob.numpy(), np.float64), t0.index.shape[0])
        grp = [g for g in model.transition_groups if g.members != [0]][0]
        Up = grp.index.shape[0] // self.k
        self.bm = (c(grp.index.numpy(), np.int64), c(grp.prob.numpy(), np.float64), Up, grp.index.shape[2])
        ints, ptrs, self.keep = [], [], []
        self.obs = []
        max_o, n_e = 1, 1
        for m, cond in enumerate(model.A):
            mod = model.modalities[m]
            O = mod.size
            lnC = c(model.lnC[m].numpy(), np.float64)
            amb = 0 if model.unambiguous[m] else 1
            if cond.gated is None:
                tab = cond.table
                arrs = [c(tab.index.numpy(), np.int64), c(tab.prob.numpy(), np.float64),
                        c(model.H[m].numpy(), np.float64), lnC, None, None]
                up, R, hit, miss, prod = tab.index.shape[0], tab.index.shape[2], 0, 0, 0
                per = R
            else:
                gt = cond.gated
                arrs = [c(gt.local.numpy(), np.float64), c(gt.select.numpy(), np.int64), c(gt.H.numpy(), np.float64),
                        lnC, c(gt.product.numpy(), np.uint8), c(gt.allow.numpy(), np.float64)]
                up, R, hit, miss, prod = gt.select.shape[0], 0, gt.hit, gt.miss, int(gt.has_product)
                per = O
            observed = 0 if mod.pre_action else 1
            if observed:
                self.obs.append(m)
                max_o, n_e = max(max_o, O), n_e * per
            ints += [0 if cond.gated is None else 1, int(mod.pre_action), observed, O, amb, up, R, hit, miss, prod]
            self.keep += [a for a in arrs if a is not None]
            ptrs += [0 if a is None else pointer(a) for a in arrs]
        self.ints = np.array(ints, dtype=np.int64)
        self.ptrs = (ctypes.c_void_p * len(ptrs))(*ptrs)
        self.n_mod, self.n_obs, self.max_o, self.max_e = len(model.A), len(self.obs), max_o, n_e
        self.eps = float(LN_FLOOR_OUTCOME)
        bgi, bgp, bgu = self.bg
        bmi, bmp, bmu, bmr = self.bm
        self.tables = (pointer(self.ints), self.ptrs, pointer(bgi), pointer(bgp), bgu, pointer(bmi), pointer(bmp),
                       bmu, bmr)
        # the C function's per-edge scratch (sizes from the model alone), allocated once
        no, S = max(self.n_obs, 1), self.S
        self.scratch = (np.empty(max_o), np.empty(no * max_o), np.empty(no * max_o * S),
                        np.empty(self.n_obs + n_e, np.int64), np.empty(n_e, np.int64), np.empty(n_e),
                        np.empty(n_e * no, np.int64))
        self.scratch_ptrs = [pointer(a) for a in self.scratch]

    def gates(self, belief: Belief) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """Each row's known gate state and its probability, or ``None`` when some row's gate is uncertain."""
        v, i = belief.val[0].numpy(), belief.idx[0]
        nzc = (v != 0).sum(1)
        if not (nzc == 1).all():
            return None
        at = np.argmax(v != 0, axis=1)
        r = np.arange(v.shape[0])
        g = at if i is None else i.numpy()[r, at]
        return np.ascontiguousarray(g, dtype=np.int64), np.ascontiguousarray(v[r, at], dtype=np.float64)

    def _buffers(self, M: int) -> tuple:
        """The output arrays for ``M`` edges (kept between calls, grown by doubling) and their addresses."""
        if getattr(self, "_cap_rows", 0) < M:
            n = max(M, 2 * getattr(self, "_cap_rows", 0), 64)
            k, S, cap = self.k, self.S, n * self.max_e
            self._out = (np.empty(n, np.int64), np.empty(n), np.empty((n, k, S)), np.empty(n), np.empty(n, np.int64),
                         np.empty(n), np.empty(cap, np.int64), np.empty(cap), np.empty((cap, self.n_obs), np.int64),
                         np.empty((cap, k, S)), np.empty((n, k, S)))
            self._out_ptrs = [pointer(a) for a in self._out]
            self._cap_rows = n
        return self._out, self._out_ptrs

    def expand(self, parent: Belief, u: np.ndarray, threshold: float, merge: bool = False):
        """``(G1 [M], predicted, children)`` for the edges ``(parent row i, u[i])``, or ``None`` when a row's gate
        is uncertain. ``children``: ``(row, prob, outcome, posterior, count, dropped)`` as
        :class:`torchact.efe.OutcomeBranches` holds them. The arrays are the kernel's buffers, valid until its
        next call (the search copies them into the tree). ``merge``: an edge's children whose posteriors are
        equal to :data:`MERGE_DECIMALS` decimals are its first such child, their probabilities summed in
        order (the sophisticated search's ``merge``, done here)."""
        if self.gates(parent) is None:
            return None
        M = parent.batch
        return self.expand_stored(parent.val, parent.idx, np.arange(M), u, threshold, merge)

    def expand_stored(self, val: list, idx: list, parents: np.ndarray, u: np.ndarray, threshold: float,
                      merge: bool = False):
        """:meth:`expand` for the beliefs at rows ``parents`` of a belief store (a tree's ``belief_val`` /
        ``belief_idx``: the gate sparse, the members dense), read by the C function itself."""
        C = self.run_stored(val, idx, parents, u, threshold, merge)
        return None if C is None else self.outputs(parents.shape[0], C)

    def run_stored(self, val: list, idx: list, parents: np.ndarray, u: np.ndarray, threshold: float,
                   merge: bool = False) -> Optional[int]:
        """The C call of :meth:`expand_stored` alone: the number of children in the kernel's buffers
        (:meth:`outputs` reads them, :meth:`commit` writes them into a tree), or ``None`` (the numpy path)."""
        M, k = parents.shape[0], self.k
        gv, gi = val[0], idx[0]
        if gi is None or gv.dtype != torch.float64 or any(val[f].dtype != torch.float64 for f in range(1, k + 1)):
            return None
        gv, gi = gv.contiguous(), gi.contiguous()
        mem_p = self._members(val)
        parents = np.ascontiguousarray(parents, dtype=np.int64)
        u = np.ascontiguousarray(u, dtype=np.int64)
        self._edges_held, self._edges = (parents, u), (pointer(parents), pointer(u))  # commit writes these edges
        out, ptrs = self._buffers(M)
        C = self.lib.gk_expand(M, k, self.S, self.G, self.n_mod, *self.tables, self._edges[0], gv.data_ptr(),
                               gi.data_ptr(), gv.shape[1], mem_p, self._edges[1], self.eps, float(threshold),
                               out[6].shape[0], self.max_o, self.max_e, int(merge), *ptrs, *self.scratch_ptrs)
        if C == -2:
            return None
        if C < 0:
            raise RuntimeError("the compiled node kernel ran out of its outcome rows (a bug: cap is an upper bound)")
        return C

    def _members(self, val: list) -> ctypes.Array:
        """The members' store addresses (contiguous tensors; kept while the store's tensors are the same)."""
        mem = val[1:self.k + 1]
        held = getattr(self, "_mem_held", None)
        if held is None or any(a is not b for a, b in zip(mem, held)):
            mem = [m.contiguous() for m in mem]
            self._mem_held, self._mem_p = mem, (ctypes.c_void_p * self.k)(*[m.data_ptr() for m in mem])
        return self._mem_p

    def outputs(self, M: int, C: int):
        """``(G1, predicted, children)`` of the last call's ``M`` edges and ``C`` children (:meth:`expand`)."""
        k = self.k
        gate_out, gval_out, Xp, G1, count, dropped, crow, cprob, cout, cX, _ = self._out
        t = torch.from_numpy
        pred = self.predicted(M)
        row = crow[:C]
        post = Belief([t(gval_out[row][:, None])] + [t(cX[:C, j]) for j in range(k)],
                      [t(gate_out[row][:, None])] + [None] * k)
        return t(G1[:M]), pred, (t(row), t(cprob[:C]), t(cout[:C]), post, t(count[:M]), t(dropped[:M]))

    def g1(self, M: int) -> np.ndarray:
        """The last call's ``G1`` ``[M]`` (the kernel's buffer: :meth:`commit` writes it into the tree)."""
        return self._out[3][:M]

    def predicted(self, M: int) -> Belief:
        """The last call's predictions ``B(u) x`` ``[M]`` (views of the kernel's buffers)."""
        t = torch.from_numpy
        gate_out, gval_out, Xp = self._out[:3]
        return Belief([t(gval_out[:M, None])] + [t(Xp[:M, j]) for j in range(self.k)],
                      [t(gate_out[:M, None])] + [None] * self.k)

    def commit(self, tree, M: int, C: int, e0: int, n0: int) -> None:
        """Write the last call's ``M`` edges (its parents and actions) and ``C`` children into ``tree`` (an
        :class:`~torchact.tree.AndOrTree` with room for them) at edges ``e0..`` and nodes ``n0..``: the fields
        ``expand`` writes before the children's values, and the children's beliefs (gk_commit)."""
        k, U = self.k, tree.edge.shape[1]
        fields = [getattr(tree, f) for f in COMMIT_FIELDS]
        if getattr(self, "_commit_held", None) is None or any(a is not b for a, b in zip(fields, self._commit_held)):
            for f, a in zip(COMMIT_FIELDS, fields):
                if not a.is_contiguous() or a.dtype != (torch.float64 if f in _COMMIT_FLOAT else torch.long):
                    raise TypeError(f"tree field {f} is not a contiguous {'float64' if f in _COMMIT_FLOAT else 'int64'}")
            self._commit_held = fields
            self._commit_F = (ctypes.c_void_p * len(fields))(*[a.data_ptr() for a in fields])
        gv, gi = tree.belief_val[0], tree.belief_idx[0]
        if (gi is None or not gv.is_contiguous() or not gi.is_contiguous() or tree.outcome.shape[1] != self.n_obs
                or any(not m.is_contiguous() for m in tree.belief_val[1:k + 1])):
            raise TypeError("the tree's belief store is not the kernel's shape (a sparse gate, dense members)")
        mem_p = self._members(tree.belief_val)
        o = self._out_ptrs
        self.lib.gk_commit(M, C, k, self.S, self.n_obs, U, e0, n0, *self._edges, o[0], o[1], o[3],
                           o[4], o[5], o[6], o[7], o[8], o[9], self._commit_F, gv.data_ptr(), gi.data_ptr(),
                           gv.shape[1], mem_p)

    def values(self, tree, M: int, R: int, e0: int, n0: int, h: np.ndarray, floor: float, horizon: bool,
               delta: float, absorbing: str, tol: float = 1e-9) -> Optional[np.ndarray]:
        """The committed children's values for the ``horizon`` (``floor * h[d]``) or ``zero`` leaf (gk_values:
        the numbers of ``_Search.child_values``), and with ``absorbing="terminal"`` the edges' (``edge_values``);
        with ``"continue"`` the offsets of the children on absorbing beliefs, whose values the caller writes
        before :meth:`edges` (none: the edges are done). ``None`` (nothing written) where an absorbing factor's
        store is wider than :data:`VALUE_MAX_WIDTH`."""
        model = self.model
        val, idx = tree.belief_val, tree.belief_idx
        width = [v.shape[1] for v in val]
        if any(m is not None and w > VALUE_MAX_WIDTH for m, w in zip(model.absorbing, width)):
            return None
        fields = [getattr(tree, f) for f in VALUE_FIELDS]
        key = fields + list(val) + [i for i in idx if i is not None]
        if getattr(self, "_value_held", None) is None or len(key) != len(self._value_held) or any(
                a is not b for a, b in zip(key, self._value_held)):
            if not all(a.is_contiguous() for a in key):
                raise TypeError("a tree field is not contiguous")
            if getattr(self, "_masks", None) is None:
                self._masks = [None if m is None else np.ascontiguousarray(m.numpy(), dtype=np.uint8)
                               for m in model.absorbing]
            P = lambda xs: (ctypes.c_void_p * len(xs))(*xs)  # noqa: E731
            self._value_held = key
            self._value_args = (len(val), P([None if m is None else pointer(m) for m in self._masks]),
                                P([v.data_ptr() for v in val]), P([None if i is None else i.data_ptr() for i in idx]),
                                np.array(width, dtype=np.int64), P([a.data_ptr() for a in fields]))
            self._width_p = pointer(self._value_args[4])
        nf, mk, vp, ip, _, T = self._value_args
        if getattr(self, "_h", None) is not h:
            self._h, self._h_c = h, np.ascontiguousarray(h, dtype=np.float64)
        if getattr(self, "_absorbed", np.empty(0)).size < R:
            self._absorbed = np.empty(max(R, 64), np.int64)
        na = self.lib.gk_values(M, R, e0, n0, len(h) - 1, pointer(self._h_c), float(floor), int(horizon),
                                float(delta), float(tol), nf, mk, vp, ip, self._width_p, T, int(absorbing == "continue"),
                                pointer(self._absorbed))
        return self._absorbed[:na].copy()

    def edges(self, tree, M: int, e0: int, delta: float) -> None:
        """The new edges' ``Q``, ``QL`` and ``e_solved`` from their children's ``V0`` / ``L0`` (after
        :meth:`values` and the absorbing children's values)."""
        self.lib.gk_edges(M, e0, float(delta), self._value_args[5])


#: the :class:`~torchact.tree.AndOrTree` fields :meth:`NodeKernel.values` reads and writes, in the C source's order
VALUE_FIELDS = ("depth", "terminal", "solved", "V0", "V", "L0", "L", "rate", "G1", "Q", "QL", "e_solved",
                "child_start", "n_child", "prob")
#: the widest absorbing factor :meth:`NodeKernel.values` sums in C (numpy's order up to 4 terms:
#: :data:`torchact.efe.SMALL_REDUCE`)
VALUE_MAX_WIDTH = 4

#: the :class:`~torchact.tree.AndOrTree` fields :meth:`NodeKernel.commit` writes, in the C source's order
COMMIT_FIELDS = ("e_node", "e_action", "G1", "n_child", "child_start", "dropped", "e_visits", "edge", "n_edges",
                 "parent_edge", "depth", "prob", "outcome")
_COMMIT_FLOAT = ("G1", "dropped", "e_visits", "prob")


def for_model(model: GenerativeModel) -> Optional[NodeKernel]:
    """The node kernel for ``model``, or ``None`` (another shape, a dense gate store, no compiler, or
    ``TORCHACT_NODE_KERNEL=0``)."""
    if os.environ.get("TORCHACT_NODE_KERNEL", "1") == "0" or _shape(model) is not None:
        return None
    if model.dense[0]:
        return None
    lib = load()
    return NodeKernel(model, lib) if lib is not None else None


#: the :class:`~torchact.tree.AndOrTree` fields the best-first descent and backup read and write, in the order of
#: the C source's ``T_*`` enum
WALK_FIELDS = ("terminal", "solved", "n_edges", "n_allowed", "edge", "Q", "e_visits", "e_solved", "child_start",
               "n_child", "prob", "visits", "ln_heuristic", "e_node", "G1", "parent_edge", "depth", "V", "V0")
_WALK_DTYPES = {"terminal": torch.bool, "solved": torch.bool, "e_solved": torch.bool, "n_edges": torch.long,
                "n_allowed": torch.long, "edge": torch.long, "child_start": torch.long, "n_child": torch.long,
                "e_node": torch.long, "parent_edge": torch.long, "depth": torch.long}


class TreeWalk:
    """Best-first's per-iteration bookkeeping in C (any model): the descent of the ``K`` walkers with their
    visits and expansion actions (:meth:`descend`, the numbers of ``_Search.select`` + ``visit`` +
    :func:`~torchact.search_base.expansion_actions` ``"one"``: the same float operations in the same order, so
    the same walkers, edges and actions) and the incremental backup of ``value="min"`` (:meth:`backup`, the
    numbers of ``_Search.backup``). The tree's field addresses are taken once per growth of the tree. The
    sums are numpy's (its pairwise blocks, ``np.add.reduceat``'s segments), ``log`` / ``exp`` libm's: numpy's
    float64 ones on a machine without AVX-512 (there numpy has SIMD forms that may differ in the last bit)."""

    def __init__(self, lib: ctypes.CDLL, num_actions: int, max_depth: int):
        self.lib, self.U, self.D = lib, num_actions, max_depth
        self._held: Optional[list] = None
        self._k = 0

    def _fields(self, tree) -> ctypes.Array:
        cur = [getattr(tree, f) for f in WALK_FIELDS]
        if self._held is None or any(a is not b for a, b in zip(cur, self._held)):
            for f, a in zip(WALK_FIELDS, cur):
                if a.dtype != _WALK_DTYPES.get(f, torch.float64) or not a.is_contiguous():
                    raise TypeError(f"tree field {f} is {a.dtype}, not contiguous {_WALK_DTYPES.get(f, torch.float64)}")
            self._held = cur
            self._F = (ctypes.c_void_p * len(cur))(*[a.data_ptr() for a in cur])
            N, E = tree.node_capacity, tree.edge_capacity
            self._emark, self._nmark = np.zeros(E, np.uint8), np.zeros(N, np.uint8)
            self._next, self._nodes = np.empty(E, np.int64), np.empty(N, np.int64)
            self._head = np.empty(self.D + 1, np.int64)
            self._bk = [pointer(a) for a in (self._head, self._next, self._nodes, self._emark, self._nmark)]
        return self._F

    def descend(self, tree, noise: np.ndarray, ln_E: Optional[np.ndarray], kappa: float, gamma: float,
                widen: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(exp_nodes, parents, actions)``: where the ``k = noise.shape[1]`` walkers stopped and the new edges'
        ``(parent, action)`` pairs; the visits of the nodes and edges passed are added to the tree."""
        levels, k, U = noise.shape
        F = self._fields(tree)
        if isinstance(noise, torch.Tensor):  # its address without a numpy view (a contiguous float64 tensor)
            if noise.dtype != torch.float64 or not noise.is_contiguous():
                raise TypeError("the walkers' noise is not a contiguous float64 tensor")
            noise_p = noise.data_ptr()
        else:
            noise_p = pointer(np.ascontiguousarray(noise, dtype=np.float64))
        if ln_E is not None and ln_E is not getattr(self, "_lnE_held", None):
            self._lnE_held, self._lnE = ln_E, np.ascontiguousarray(ln_E, dtype=np.float64)
        lnE = None if ln_E is None else pointer(self._lnE)
        if k > self._k or levels * k > self._kw[7].size:
            self._k = k
            # exp_nodes, n_exp, parents, acts, cur, live, e_of [k]; pn, pe [levels k]; lg, ex [U]
            self._kw = [np.empty(k, np.int64) for _ in range(7)] + [np.empty(levels * k, np.int64) for _ in range(2)] \
                + [np.empty(U), np.empty(U)]
            self._kp = [pointer(a) for a in self._kw]
        n = self.lib.bf_descend(k, U, levels, F, noise_p, lnE, float(kappa), float(gamma), float(widen),
                                *self._kp)
        if n < 0:
            raise RuntimeError("a best-first walker passed the noise's levels or met a node without an edge to take"
                               " (a bug)")
        exp_nodes, n_exp, parents, acts = self._kw[:4]
        return exp_nodes[:int(n_exp[0])].copy(), parents[:n].copy(), acts[:n].copy()

    def backup(self, tree, new_edges: np.ndarray, delta: float) -> None:
        """``value="min"``'s incremental backup of ``new_edges`` and their ancestors, in the tree."""
        F = self._fields(tree)
        fresh = np.ascontiguousarray(new_edges, dtype=np.int64)
        if self.lib.bf_backup(fresh.size, pointer(fresh), self.U, self.D, F, float(delta), *self._bk) < 0:
            raise RuntimeError("the compiled backup met a depth past d_max (a bug)")


def walk_for(model: GenerativeModel, max_depth: int) -> Optional[TreeWalk]:
    """The compiled best-first bookkeeping for a tree of ``model``, or ``None`` (no compiler, or
    ``TORCHACT_NODE_KERNEL=0``): the numpy path."""
    if os.environ.get("TORCHACT_NODE_KERNEL", "1") == "0":
        return None
    lib = load()
    return TreeWalk(lib, model.num_actions, max_depth) if lib is not None else None
