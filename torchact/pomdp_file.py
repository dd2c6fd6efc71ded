"""Cassandra's ``.pomdp`` file format: the parser (the environment and the :class:`GenerativeModel` builder
live with the other problems, in :mod:`problems.pomdp`).

The format (pomdp-solve's ``pomdp-file-spec``; read by pomdp-solve, APPL/SARSOP and POMDPs.jl's
POMDPFiles) is a preamble followed by entries::

    discount: 0.95
    values: reward            # or cost (then every R value is negated)
    states: tiger-left tiger-right     # a count (states: 2) or names; likewise actions / observations
    actions: listen open-left open-right
    observations: tiger-left tiger-right
    start: uniform            # optional (default uniform): S probabilities, uniform, one state,
                              # "start include: s1 s2 ..." or "start exclude: s1 ..." (uniform over them)
    T: listen identity        # T: a : s : s' p  |  T: a : s  <row of S | uniform>
                              # T: a  <S x S matrix | uniform | identity>
    O: listen : tiger-left 0.85 0.15   # O: a : s' : o p | O: a : s' <row of O | uniform> | O: a <S x O | uniform>
    R: listen : * : * : * -1  # R: a : s : s' : o v | R: a : s : s' <row of O> | R: a : s <S x O matrix>

Every ``a``/``s``/``o`` may be a name, an index or ``*`` (all). Later entries override earlier ones
cell by cell. Comments run from ``#`` to the end of the line; whitespace (newlines included) only
separates tokens.

**Storage.** Each of T, O and R is kept as the list of its entries (an *op*: the fixed indices, the
free axes and the values, with a sequence number); the final value of a cell is the value of the last
op that covers it. Ops with the same fixed axes cover the same cells, so per pattern of fixed axes only
the last op per key matters and a query is one ``searchsorted`` per pattern (at most 16). T and O are then
materialised as COO triplets (only cells some op sets to a non-zero value are visited), so a large file
never becomes a dense ``S x S`` array unless it is written as one (``uniform`` is dense by definition).

**Into the generative model** (:func:`problems.pomdp.build_model`, docs/pomdp.md):

* ``B[u][s', s] = T(s' | s, u)``; ``A_obs[u][o, s'] = O(o | s', u)`` (action-dependent, evaluated on the
  child belief); tables that do not depend on the action are stored once.
* The reward ``R(s, u, s', o)`` becomes a *pre-action* modality ``reward`` whose outcomes are the distinct
  reward values ``v_1 < ... < v_K`` of the file: ``P(v_k | s, u) = sum_{s', o} T(s'|s,u) O(o|s',u)
  [R(s,u,s',o) = v_k]`` (exact: it is the distribution of the reward the environment pays). Its
  utilities are ``C = reward_scale * v`` so that ``ln C = log_softmax(reward_scale * v)``; the expected
  ``-o . ln C`` is then ``-reward_scale * E[r | s, u]`` up to a constant.
* ``D = start``.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np


__all__ = ["PomdpError", "PomdpParseError", "PomdpSpec", "parse_pomdp", "load_pomdp", "PROB_TOL", "MAX_CELLS", "MAX_COUNT", "MAX_FILE_BYTES"]

#: Tolerance on ``sum = 1`` for every T row, O row and the start distribution.
PROB_TOL = 1e-4
#: Refuse a table whose entries cover more cells than this in all (a wildcard ``uniform`` over a huge
#: space is dense by definition; such a file should be written sparsely). ``identity`` counts its
#: diagonal, and ``states x actions`` (one T row and one O row each) is checked against it in the preamble.
MAX_CELLS = 10_000_000
#: Largest count accepted for states / actions / observations (each gets a list of labels).
MAX_COUNT = 2_000_000
#: Largest file read (``--pomdp /dev/zero`` must not read forever); a file is text, about 10 bytes a cell.
MAX_FILE_BYTES = 256 * 2**20


class PomdpError(ValueError):
    """A ``.pomdp`` file is malformed or inconsistent; the message names the file and the place."""


class PomdpParseError(PomdpError):
    """A syntax error: the message gives ``file:line:col``, what was expected and what was found."""

    def __init__(self, filename: str, line: int, col: int, expected: str, found: str):
        self.filename, self.line, self.col, self.expected, self.found = filename, line, col, expected, found
        super().__init__(f"{filename}:{line}:{col}: expected {expected}, found {found}")


# --------------------------------------------------------------------------------------------------
# Tokens
# --------------------------------------------------------------------------------------------------
_TOKEN = re.compile(r"""
    (?P<ws>[ \t\r\f\v]+) | (?P<nl>\n) | (?P<comment>\#[^\n]*)
  | (?P<colon>:) | (?P<star>\*)
  | (?P<number>[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)
  | (?P<name>[A-Za-z][A-Za-z0-9_\-]*)
""", re.VERBOSE)

_PREAMBLE = ("discount", "values", "states", "actions", "observations")
_KEYWORDS = set(_PREAMBLE) | {"start", "T", "O", "R"}


@dataclass(slots=True)
class _Tok:
    kind: str  # colon | star | number | name | eof
    text: str
    line: int
    col: int

    def describe(self) -> str:
        return "end of file" if self.kind == "eof" else f"{self.text!r}"


def _tokenize(text: str, filename: str) -> list[_Tok]:
    toks: list[_Tok] = []
    pos, line, line_start, n = 0, 1, 0, len(text)
    for m in _TOKEN.finditer(text):
        if m.start() != pos:  # finditer skipped something no token matches
            break
        kind = m.lastgroup
        if kind == "nl":
            line, line_start = line + 1, m.end()
        elif kind not in ("ws", "comment"):
            toks.append(_Tok(kind, m.group(), line, pos - line_start + 1))
        pos = m.end()
    if pos < n:
        raise PomdpParseError(filename, line, pos - line_start + 1, "a name, a number, ':' or '*'", repr(text[pos]))
    toks.append(_Tok("eof", "", line, pos - line_start + 1))
    return toks


# --------------------------------------------------------------------------------------------------
# Ops: the entries of one table, resolved "last entry wins"
# --------------------------------------------------------------------------------------------------
@dataclass
class _Op:
    seq: int
    fixed: tuple[Optional[int], ...]  # per axis: an index, or None (free: wildcard or row/matrix axis)
    values: np.ndarray                # broadcastable to the free axes' sizes (size-1 where constant)
    line: int
    diag: bool = False                # ``identity``: 1 on the cells whose last two indices agree (values unused)


class _Table:
    """The ops of one of T / O / R over ``axes`` (names) with ``sizes``; a cell's value is the last op's."""

    def __init__(self, name: str, axes: Sequence[str], sizes: Sequence[int]):
        self.name, self.axes, self.sizes = name, tuple(axes), tuple(int(s) for s in sizes)
        self.ops: list[_Op] = []
        self._index: Optional[dict] = None

    def add(self, op: _Op) -> None:
        self.ops.append(op)
        self._index = None

    def _build(self) -> dict:
        """Per pattern of fixed axes: sorted keys and, per key, the last op (seq, value offset, strides)."""
        groups: dict[tuple[bool, ...], list[_Op]] = {}
        for op in self.ops:
            if op.diag:
                continue  # applied in query(), one comparison per identity entry
            groups.setdefault(tuple(f is not None for f in op.fixed), []).append(op)
        index = {}
        for pat, ops in groups.items():
            fixed_axes = [a for a, p in enumerate(pat) if p]
            keys = np.array([self._key([op.fixed[a] for a in fixed_axes], fixed_axes) for op in ops], dtype=np.int64)
            seqs = np.array([op.seq for op in ops], dtype=np.int64)
            order = np.lexsort((seqs, keys))           # by key, then seq: the last per key wins
            keys, seqs = keys[order], seqs[order]
            last = np.ones(len(keys), dtype=bool)
            last[:-1] = keys[1:] != keys[:-1]
            chosen = [ops[i] for i in order[last]]
            offsets, strides, bufs, off = [], [], [], 0
            for op in chosen:
                v = np.asarray(op.values, dtype=np.float64).reshape(op.values.shape)
                st = [0] * len(self.axes)
                acc = 1
                for a in reversed(range(len(self.axes))):
                    if v.shape[a] > 1:
                        st[a] = acc
                    acc *= v.shape[a]
                offsets.append(off)
                strides.append(st)
                bufs.append(v.reshape(-1))
                off += v.size
            index[pat] = (fixed_axes, keys[last], seqs[last], np.array(offsets, dtype=np.int64),
                          np.array(strides, dtype=np.int64).reshape(len(chosen), len(self.axes)),
                          np.concatenate(bufs) if bufs else np.zeros(0),
                          np.array([op.line for op in chosen], dtype=np.int64))
        return index

    def _key(self, vals, axes) -> int:
        k = 0
        for v, a in zip(vals, axes):
            k = k * self.sizes[a] + int(v)
        return k

    def query(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Values, op seq (-1: no op, value 0) and source line of the cells ``pts [Q, naxes]``."""
        if self._index is None:
            self._index = self._build()
        Q = pts.shape[0]
        val = np.zeros(Q)
        seq = np.full(Q, -1, dtype=np.int64)
        line = np.zeros(Q, dtype=np.int64)
        for pat, (fixed_axes, keys, seqs, offs, strides, buf, lines) in self._index.items():
            k = np.zeros(Q, dtype=np.int64)
            for a in fixed_axes:
                k = k * self.sizes[a] + pts[:, a]
            pos = np.searchsorted(keys, k)
            pos_c = np.minimum(pos, len(keys) - 1)
            hit = (pos < len(keys)) & (keys[pos_c] == k) & (seqs[pos_c] > seq)
            if not hit.any():
                continue
            j = pos_c[hit]
            flat = offs[j] + (strides[j] * pts[hit]).sum(1)
            val[hit], seq[hit], line[hit] = buf[flat], seqs[j], lines[j]
        for op in self.ops:
            if not op.diag:
                continue
            hit = (pts[:, -1] == pts[:, -2]) & (op.seq > seq)
            if op.fixed[0] is not None:
                hit &= pts[:, 0] == op.fixed[0]
            val[hit], seq[hit], line[hit] = 1.0, op.seq, op.line
        return val, seq, line

    def check_cells(self) -> None:
        """Count the cells the entries cover (no allocation) and refuse more than :data:`MAX_CELLS`, so
        that a file whose O is too large is refused before its T is materialised."""
        total = 0
        for op in self.ops:
            if op.diag:
                total += (self.sizes[0] if op.fixed[0] is None else 1) * self.sizes[-1]
            elif (np.asarray(op.values) != 0).any():
                total += int(np.prod([self.sizes[a] for a, f in enumerate(op.fixed) if f is None]))
            if total > MAX_CELLS:
                raise PomdpError(f"{self.name}: the entries up to line {op.line} cover {total} cells in all (more "
                                 f"than {MAX_CELLS}, torchact.pomdp_file.MAX_CELLS, 'identity' counting its "
                                 f"diagonal); write the table sparsely or the model smaller")

    def candidates(self) -> np.ndarray:
        """Every cell some op sets to a non-zero value, ``[Q, naxes]`` (unique, C order)."""
        chunks, single, total = [], [], 0
        for op in self.ops:
            if op.diag:  # identity: the diagonal of one action, or of every action
                acts = np.arange(self.sizes[0]) if op.fixed[0] is None else np.array([op.fixed[0]], dtype=np.int64)
                r = self.sizes[-1]
                total += len(acts) * r
                if total > MAX_CELLS:
                    raise PomdpError(f"{self.name}: the entries up to line {op.line} cover {total} cells in all (more "
                                     f"than {MAX_CELLS}, 'identity' counting its diagonal); write a smaller model")
                a, k = np.repeat(acts, r), np.tile(np.arange(r, dtype=np.int64), len(acts))
                chunks.append(np.stack([a, k, k], 1))
                continue
            v = np.asarray(op.values)
            if not (v != 0).any():
                continue
            if all(f is not None for f in op.fixed):  # one cell: collected and stacked at once (fast path)
                single.append(op.fixed)
                continue
            grids = [np.array([f], dtype=np.int64) if f is not None else np.arange(self.sizes[a])
                     for a, f in enumerate(op.fixed)]
            n = int(np.prod([len(g) for g in grids]))
            total += n
            if total > MAX_CELLS:
                raise PomdpError(f"{self.name}: the entries up to line {op.line} cover {total} cells in all (more "
                                 f"than {MAX_CELLS}); write the table sparsely")
            mesh = np.meshgrid(*grids, indexing="ij")
            pts = np.stack([m.reshape(-1) for m in mesh], 1)
            # keep only the cells this op makes non-zero
            vv = np.broadcast_to(v, tuple(len(g) if op.fixed[a] is None else 1 for a, g in enumerate(grids)))
            chunks.append(pts[vv.reshape(-1) != 0])
        if single:
            chunks.append(np.array(single, dtype=np.int64).reshape(-1, len(self.axes)))
        if not chunks:
            return np.zeros((0, len(self.axes)), dtype=np.int64)
        pts = np.concatenate(chunks)
        flat = np.ravel_multi_index(pts.T, self.sizes)
        flat = np.unique(flat)
        return np.stack(np.unravel_index(flat, self.sizes), 1).astype(np.int64)

    def depends_on(self, axis: int) -> bool:
        """Whether any op fixes ``axis`` or gives values varying along it."""
        return any(op.fixed[axis] is not None or np.asarray(op.values).shape[axis] > 1
                   or (op.diag and axis >= len(self.axes) - 2) for op in self.ops)


# --------------------------------------------------------------------------------------------------
# The parsed file
# --------------------------------------------------------------------------------------------------
@dataclass
class PomdpSpec:
    """A parsed ``.pomdp`` file: names, discount, start distribution and resolved T / O (COO) and R.

    T: ``(a, s, s2, p)`` arrays, sorted by ``(a, s, s2)``; O: ``(a, s2, o, p)`` likewise; both contain every
    non-zero cell. ``reward(a, s, s2, o)`` evaluates R (already negated for ``values: cost``).
    """

    filename: str
    discount: float
    values: str
    states: list[str]
    actions: list[str]
    observations: list[str]
    start: np.ndarray
    T: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    O: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    _R: _Table = field(repr=False)

    @property
    def num_states(self) -> int:
        return len(self.states)

    @property
    def num_actions(self) -> int:
        return len(self.actions)

    @property
    def num_observations(self) -> int:
        return len(self.observations)

    def reward(self, a, s, s2, o) -> np.ndarray:
        """``R(s, a, s', o)`` (a reward: costs are negated), vectorised over equal-shape index arrays."""
        a, s, s2, o = np.broadcast_arrays(*(np.asarray(x, dtype=np.int64) for x in (a, s, s2, o)))
        pts = np.stack([a.reshape(-1), s.reshape(-1), s2.reshape(-1), o.reshape(-1)], 1)
        v, _, _ = self._R.query(pts)
        v = -v if self.values == "cost" else v
        return v.reshape(a.shape)

    def reward_depends_on(self) -> tuple[bool, bool]:
        """Whether R depends on ``(s', o)``: ``(next state, observation)``."""
        return self._R.depends_on(2), self._R.depends_on(3)

    def T_dense(self) -> np.ndarray:
        """``[U, S, S']`` dense ``T(s' | s, a)`` (for small files and tests)."""
        out = np.zeros((self.num_actions, self.num_states, self.num_states))
        a, s, s2, p = self.T
        out[a, s, s2] = p
        return out

    def O_dense(self) -> np.ndarray:
        """``[U, S', O]`` dense ``O(o | s', a)``."""
        out = np.zeros((self.num_actions, self.num_states, self.num_observations))
        a, s2, o, p = self.O
        out[a, s2, o] = p
        return out

    def R_dense(self) -> np.ndarray:
        """``[U, S, S', O]`` dense rewards (small files only)."""
        U, S, Ob = self.num_actions, self.num_states, self.num_observations
        g = np.stack([x.reshape(-1) for x in np.meshgrid(np.arange(U), np.arange(S), np.arange(S), np.arange(Ob),
                                                            indexing="ij")], 1)
        return self.reward(g[:, 0], g[:, 1], g[:, 2], g[:, 3]).reshape(U, S, S, Ob)


# --------------------------------------------------------------------------------------------------
# Parser (recursive descent over the token list)
# --------------------------------------------------------------------------------------------------
class _Parser:
    def __init__(self, text: str, filename: str, tol: float):
        self.f = filename
        self.toks = _tokenize(text, filename)
        self.i = 0
        self.tol = tol
        self.seq = 0
        self.pre: dict[str, object] = {}
        self.pre_line: dict[str, int] = {}

    # -- token helpers ------------------------------------------------------------------------
    def peek(self, k: int = 0) -> _Tok:
        return self.toks[min(self.i + k, len(self.toks) - 1)]

    def next(self) -> _Tok:
        t = self.toks[self.i]
        if t.kind != "eof":
            self.i += 1
        return t

    def fail(self, expected: str, tok: Optional[_Tok] = None):
        tok = tok or self.peek()
        raise PomdpParseError(self.f, tok.line, tok.col, expected, tok.describe())

    def expect(self, kind: str, what: str) -> _Tok:
        if self.peek().kind != kind:
            self.fail(what)
        return self.next()

    def colon(self, after: str) -> None:
        self.expect("colon", f"':' after {after}")

    def number(self, what: str) -> float:
        t = self.peek()
        if t.kind != "number":
            self.fail(what)
        self.next()
        v = float(t.text)
        if not math.isfinite(v):
            self.fail(f"{what} (a finite number)", t)
        return v

    def at_section_start(self) -> bool:
        """The next tokens begin a preamble line, a start line or an entry (``KEYWORD :``)."""
        t, t1, t2 = self.peek(), self.peek(1), self.peek(2)
        if t.kind != "name" or t.text not in _KEYWORDS:
            return False
        if t1.kind == "colon":
            return True
        return t.text == "start" and t1.kind == "name" and t1.text in ("include", "exclude") and t2.kind == "colon"

    # -- preamble -------------------------------------------------------------------------------
    def names(self, what: str) -> list[str]:
        tok = self.peek()
        if tok.kind == "number":
            self.next()
            if not re.fullmatch(r"[+]?\d+", tok.text) or int(tok.text) < 1:
                self.fail(f"a positive integer count of {what} or a list of names", tok)
            n = int(tok.text)
            if n > MAX_COUNT:
                self.fail(f"a count of {what} of at most {MAX_COUNT}", tok)
            return [str(i) for i in range(n)]
        out: list[str] = []
        while self.peek().kind == "name" and not self.at_section_start():
            t = self.next()
            if t.text in out:
                raise PomdpError(f"{self.f}:{t.line}:{t.col}: {what[:-1]} name {t.text!r} is listed twice")
            out.append(t.text)
        if not out:
            self.fail(f"a count of {what} or a list of names")
        return out

    def preamble(self) -> None:
        while self.peek().kind == "name" and self.peek().text in _PREAMBLE and self.peek(1).kind == "colon":
            key = self.next()
            self.next()
            if key.text in self.pre:
                raise PomdpError(f"{self.f}:{key.line}:{key.col}: '{key.text}:' is given twice "
                                 f"(first at line {self.pre_line[key.text]})")
            self.pre_line[key.text] = key.line
            if key.text == "discount":
                t = self.peek()
                v = self.number("a discount factor")
                if not 0 <= v <= 1:
                    self.fail("a discount factor in [0, 1]", t)
                self.pre["discount"] = v
            elif key.text == "values":
                t = self.peek()
                if t.kind != "name" or t.text not in ("reward", "cost"):
                    self.fail("'reward' or 'cost'")
                self.next()
                self.pre["values"] = t.text
            else:
                self.pre[key.text] = self.names(key.text)
        t = self.peek()
        missing = [k for k in _PREAMBLE if k not in self.pre]
        if missing:
            if t.kind == "name" and t.text in _PREAMBLE:
                self.fail(f"':' after {t.text!r}", self.peek(1))
            raise PomdpParseError(self.f, t.line, t.col,
                                  f"the preamble line(s) {', '.join(m + ':' for m in missing)} "
                                  f"(all five must precede start, T, O and R)", t.describe())
        self.S, self.A, self.Ob = (len(self.pre[k]) for k in ("states", "actions", "observations"))
        if self.S * self.A > MAX_CELLS:  # T and O each need a row per (action, state): checked before any
            raise PomdpError(f"{self.f}: {self.S} states x {self.A} actions = {self.S * self.A} rows of T (and of O), "
                             f"more than MAX_CELLS = {MAX_CELLS} (torchact.pomdp_file.MAX_CELLS)")

    # -- references -------------------------------------------------------------------------------
    def ref(self, what: str, allow_star: bool = True) -> Optional[int]:
        """A name, an index or ``*`` (None) from the ``what`` set (states / actions / observations)."""
        t = self.peek()
        names: list[str] = self.pre[what]
        if t.kind == "star" and allow_star:
            self.next()
            return None
        if t.kind == "number":
            self.next()
            if not re.fullmatch(r"\d+", t.text):
                self.fail(f"a {what[:-1]} name or index (a non-negative integer)", t)
            k = int(t.text)
            if k >= len(names):
                raise PomdpError(f"{self.f}:{t.line}:{t.col}: {what[:-1]} index {k} out of range "
                                 f"(there are {len(names)} {what})")
            return k
        if t.kind == "name" and not self.at_section_start():
            self.next()
            try:
                return names.index(t.text)
            except ValueError:
                shown = ", ".join(names[:20]) + (", ..." if len(names) > 20 else "")
                raise PomdpError(f"{self.f}:{t.line}:{t.col}: unknown {what[:-1]} {t.text!r}; "
                                 f"the {what} are {shown}") from None
        self.fail(f"a {what[:-1]} name, index" + (" or '*'" if allow_star else ""))

    def numbers(self, n: int, what: str) -> np.ndarray:
        out = np.empty(n)
        for k in range(n):
            out[k] = self.number(f"{what} (number {k + 1} of {n})")
        return out

    # -- start ----------------------------------------------------------------------------------
    def start(self) -> np.ndarray:
        S = self.S
        if not (self.peek().kind == "name" and self.peek().text == "start"):
            return np.full(S, 1.0 / S)  # the spec: start is optional; pomdp-solve's default is uniform
        kw = self.next()
        self.pre_line["start"] = kw.line
        if self.peek().kind == "name" and self.peek().text in ("include", "exclude"):
            mode = self.next().text
            self.colon(f"'start {mode}'")
            chosen = np.zeros(S, dtype=bool)
            n = 0
            while self.peek().kind in ("name", "number", "star") and not self.at_section_start():
                r = self.ref("states")
                chosen[slice(None) if r is None else r] = True
                n += 1
            if n == 0:
                self.fail(f"a list of states after 'start {mode}:'")
            if mode == "exclude":
                chosen = ~chosen
            if not chosen.any():
                raise PomdpError(f"{self.f}:{kw.line}: 'start exclude:' excludes every state")
            return chosen / chosen.sum()
        self.colon("'start'")
        t = self.peek()
        if t.kind == "name" and t.text == "uniform":
            self.next()
            return np.full(S, 1.0 / S)
        if t.kind == "name" and not self.at_section_start():
            d = np.zeros(S)
            d[self.ref("states", allow_star=False)] = 1.0
            return d
        d = self.numbers(S, f"a start probability for each of the {S} states, 'uniform' or a state name")
        if (d < 0).any():
            raise PomdpError(f"{self.f}:{t.line}: start: negative probability {d[d < 0][0]:g} "
                             f"for state {self.pre['states'][int(np.argmax(d < 0))]!r}")
        if abs(d.sum() - 1) > self.tol:
            raise PomdpError(f"{self.f}:{t.line}: start: probabilities sum to {d.sum():.6g}, "
                             f"expected 1 (tolerance {self.tol})")
        return d / d.sum()

    # -- entries ----------------------------------------------------------------------------------
    def _emit(self, table: _Table, fixed: list, values: np.ndarray, line: int, kind: str) -> None:
        """Record one op; ``values`` is shaped over all axes (1 where constant)."""
        if kind == "prob" and (values < 0).any():
            raise PomdpError(f"{self.f}:{line}: {table.name}: negative probability {values[values < 0].flat[0]:g}")
        if kind == "prob" and (values > 1 + self.tol).any():
            raise PomdpError(f"{self.f}:{line}: {table.name}: probability {values[values > 1].flat[0]:g} > 1")
        table.add(_Op(self.seq, tuple(fixed), values, line))
        self.seq += 1

    def entry(self, T: _Table, O: _Table, R: _Table) -> None:
        kw = self.next()
        self.next()  # ':'
        line = kw.line
        S, Ob = self.S, self.Ob
        if kw.text == "T":
            a = self.ref("actions")
            if self.peek().kind != "colon":  # T: a  <matrix>
                self.matrix(T, [a, None, None], (S, S), line, square=True)
                return
            self.next()
            s = self.ref("states")
            if self.peek().kind != "colon":  # T: a : s  <row>
                self.row(T, [a, s, None], S, line)
                return
            self.next()
            s2 = self.ref("states")
            p = self.number("a probability")
            self._emit(T, [a, s, s2], np.ones((1, 1, 1)) * p, line, "prob")
        elif kw.text == "O":
            a = self.ref("actions")
            if self.peek().kind != "colon":  # O: a  <matrix S x O>
                self.matrix(O, [a, None, None], (S, Ob), line, square=S == Ob)
                return
            self.next()
            s2 = self.ref("states")
            if self.peek().kind != "colon":
                self.row(O, [a, s2, None], Ob, line)
                return
            self.next()
            o = self.ref("observations")
            p = self.number("a probability")
            self._emit(O, [a, s2, o], np.ones((1, 1, 1)) * p, line, "prob")
        else:  # R
            a = self.ref("actions")
            self.colon("the action of an R entry ('R: a : s ...': the state is required)")
            s = self.ref("states")
            if self.peek().kind != "colon":  # R: a : s  <matrix S' x O>
                vals = self.numbers(S * Ob, f"an {S} x {Ob} reward matrix (next state x observation)")
                self._emit(R, [a, s, None, None], vals.reshape(1, 1, S, Ob), line, "value")
                return
            self.next()
            s2 = self.ref("states")
            if self.peek().kind != "colon":  # R: a : s : s'  <row of O>
                vals = self.numbers(Ob, f"a row of {Ob} rewards (one per observation)")
                self._emit(R, [a, s, s2, None], vals.reshape(1, 1, 1, Ob), line, "value")
                return
            self.next()
            o = self.ref("observations")
            v = self.number("a reward value")
            self._emit(R, [a, s, s2, o], np.full((1, 1, 1, 1), v), line, "value")

    def row(self, table: _Table, fixed: list, n: int, line: int) -> None:
        """A row over the last axis: ``uniform`` or ``n`` probabilities."""
        t = self.peek()
        shape = [1] * len(fixed)
        if t.kind == "name" and t.text == "uniform":
            self.next()
            self._emit(table, fixed, np.full(shape, 1.0 / n), line, "prob")
            return
        vals = self.numbers(n, f"'uniform' or a row of {n} probabilities")
        shape[-1] = n
        self._emit(table, fixed, vals.reshape(shape), line, "prob")

    def matrix(self, table: _Table, fixed: list, dims: tuple[int, int], line: int, square: bool) -> None:
        """A matrix over the last two axes: ``uniform``, ``identity`` (square only) or ``r x c`` numbers."""
        t = self.peek()
        r, c = dims
        if t.kind == "name" and t.text == "uniform":
            self.next()
            self._emit(table, fixed, np.full((1, 1, 1), 1.0 / c), line, "prob")
            return
        if t.kind == "name" and t.text == "identity":
            if not square:
                self.fail(f"'uniform' or a {r} x {c} matrix ('identity' needs as many observations as states)")
            self.next()
            # identity: the whole matrix set to 0 (one op), then its diagonal as one op ranked just after
            # it, so that together they override what came before and are overridden by what follows
            # (one op, not r: 'states: 9000000' with 'T: * identity' must not build 9e6 Python objects)
            self._emit(table, fixed, np.zeros((1, 1, 1)), line, "prob")
            table.add(_Op(self.seq, (fixed[0], None, None), np.ones((1, 1, 1)), line, diag=True))
            self.seq += 1
            return
        vals = self.numbers(r * c, f"'uniform'{', identity' if square else ''} or a {r} x {c} matrix")
        self._emit(table, fixed, vals.reshape(1, r, c), line, "prob")

    def parse(self) -> PomdpSpec:
        self.preamble()
        start = self.start()
        U, S, Ob = self.A, self.S, self.Ob
        T = _Table("T", ("action", "state", "next state"), (U, S, S))
        O = _Table("O", ("action", "next state", "observation"), (U, S, Ob))
        R = _Table("R", ("action", "state", "next state", "observation"), (U, S, S, Ob))
        while self.peek().kind != "eof":
            t, t1 = self.peek(), self.peek(1)
            if t.kind == "name" and t.text in ("T", "O", "R") and t1.kind == "colon":
                self.entry(T, O, R)
            elif t.kind == "name" and t.text in _PREAMBLE + ("start",) and (t1.kind == "colon" or t.text == "start"):
                first = self.pre_line.get(t.text)
                if first is not None:
                    raise PomdpError(f"{self.f}:{t.line}:{t.col}: '{t.text}' is given twice (first at line {first})")
                raise PomdpError(f"{self.f}:{t.line}:{t.col}: '{t.text}' must come "
                                 f"{'before start and ' if t.text != 'start' else ''}before every T, O and R entry")
            else:
                self.fail("an entry 'T:', 'O:' or 'R:'")
        T.check_cells()
        O.check_cells()
        Tc = self._resolve(T, "T", lambda k: f"action {self.pre['actions'][k[0]]!r}, state {self.pre['states'][k[1]]!r}")
        Oc = self._resolve(O, "O", lambda k: f"action {self.pre['actions'][k[0]]!r}, next state "
                                              f"{self.pre['states'][k[1]]!r}")
        return PomdpSpec(self.f, float(self.pre["discount"]), str(self.pre["values"]), list(self.pre["states"]),
                         list(self.pre["actions"]), list(self.pre["observations"]), start, Tc, Oc, R)

    def _resolve(self, table: _Table, name: str, row_name) -> tuple[np.ndarray, ...]:
        """The non-zero cells of T or O as COO, every row checked to sum to 1."""
        pts = table.candidates()
        val, _, lines = table.query(pts)
        keep = val != 0
        pts, val, lines = pts[keep], val[keep], lines[keep]
        U, S = table.sizes[0], table.sizes[1]
        rows = pts[:, 0] * S + pts[:, 1]
        sums = np.bincount(rows, weights=val, minlength=U * S)
        bad = np.abs(sums - 1) > self.tol
        if bad.any():
            r = int(np.argmax(bad))
            key = (r // S, r % S)
            where = lines[rows == r]
            ls = sorted(set(int(x) for x in where))
            last = (f"; its cells are set by the entries at line(s) {', '.join(map(str, ls[-6:]))}" if ls
                    else "; no entry defines it")
            raise PomdpError(f"{self.f}: {name} for {row_name(key)} sums to {sums[r]:.6g}, expected 1 "
                             f"(tolerance {self.tol}){last}")
        val = val / sums[rows]
        return pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(), val


def parse_pomdp(text: str, filename: str = "<string>", *, tol: float = PROB_TOL) -> PomdpSpec:
    """Parse the text of a ``.pomdp`` file (raises :class:`PomdpError` naming the place and the fault)."""
    return _Parser(text, filename, tol).parse()


def load_pomdp(path: str, *, tol: float = PROB_TOL) -> PomdpSpec:
    """Read and parse a ``.pomdp`` file."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(1 << 16)
            if b"\0" not in data:  # bounded: /dev/zero or a huge file is refused, not read to the end
                data += fh.read(max(0, MAX_FILE_BYTES + 1 - len(data)))
    except OSError as e:
        raise PomdpError(f"{path}: cannot read the file ({e.strerror or e})") from None
    if len(data) > MAX_FILE_BYTES:
        raise PomdpError(f"{path}: larger than {MAX_FILE_BYTES} bytes (torchact.pomdp_file.MAX_FILE_BYTES); "
                         f"not read further")
    if b"\0" in data:
        raise PomdpError(f"{path}: not a text file (a NUL byte at byte {data.index(0)})")
    try:
        text = data.decode("utf-8", errors="strict")
    except UnicodeDecodeError as e:
        raise PomdpError(f"{path}: not a UTF-8 text file (byte {e.start})") from None
    return parse_pomdp(text, os.fspath(path), tol=tol)
