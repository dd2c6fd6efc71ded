"""pymdp-style models in and out: lists of numpy arrays ``A``, ``B``, ``C``, ``D`` (infer-actively/pymdp).

pymdp's layout (v0.x and v1):

* ``A[m]``: ``(O_m, S_1, ..., S_F)``, or ``(O_m, *[S_f for f in A_dependencies[m]])``;
  ``A[m][o, s...] = P(o_m = o | s)``.
* ``B[f]``: ``(S_f, S_f, U_f)``, or ``(S_f, *[S_g for g in B_dependencies[f]], U_f)``;
  ``B[f][s', s..., u] = P(s_f' = s' | s, u_f = u)``. Every state factor has its own control factor of
  size ``U_f`` (``U_f = 1``: uncontrolled).
* ``C[m]``: ``(O_m,)`` log-preferences, softmaxed by pymdp (so ``ln C = log_softmax(C)``, as here);
  ``D[f]``: ``(S_f,)``.

torchact has **one** action set, so the model's actions are the joint control states: the product of the
``U_f`` in C order (the last factor fastest), keeping only the factors with ``U_f > 1``. Joint action
``u`` sets ``u_f = np.unravel_index(u, U_controlled)[f]``; its name is ``"name_f=label"`` joined by
``","`` (a single controlled factor keeps its own labels). :func:`to_pymdp` inverts this.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from .model import Factor, GenerativeModel, Modality, ModelError, Transition

__all__ = ["from_pymdp", "to_pymdp"]


def _arrays(x, what: str) -> list[np.ndarray]:
    if isinstance(x, np.ndarray) and x.dtype == object:
        x = list(x)
    elif isinstance(x, (np.ndarray, torch.Tensor)):
        x = [x]
    if not isinstance(x, (list, tuple)):
        raise ModelError(f"{what}: expected a list of arrays (pymdp's object array), got {type(x).__name__}")
    return [np.asarray(a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else a, dtype=np.float64) for a in x]


def from_pymdp(A, B, C=None, D=None, A_dependencies: Optional[Sequence[Sequence[int]]] = None,
               B_dependencies: Optional[Sequence[Sequence[int]]] = None, *, E=None,
               factor_names: Optional[Sequence[str]] = None, modality_names: Optional[Sequence[str]] = None,
               control_names: Optional[Sequence[Optional[Sequence[str]]]] = None,
               absorbing="auto", dtype: torch.dtype = torch.float64, name: str = "pymdp") -> GenerativeModel:
    """A :class:`GenerativeModel` from pymdp-layout arrays (module docstring).

    Args:
        A, B, C, D: lists of arrays in pymdp's layout (``C`` default: no preference; ``D``: uniform).
        A_dependencies: per modality, the factors ``A[m]`` depends on (default: all, in order).
        B_dependencies: per factor, the factors ``B[f]`` depends on (default: itself).
        E: optional prior over the joint actions ``[U]``.
        factor_names, modality_names: names (default ``f0, f1, ...`` and ``m0, m1, ...``).
        control_names: per factor, the names of its ``U_f`` control states (default ``0, 1, ...``).
        absorbing: passed to :class:`GenerativeModel`; ``"auto"`` (default) derives absorbing states from B
            for the controlled factors only. An uncontrolled factor (``U_f = 1``) whose B is the identity
            (a static context) would otherwise count as absorbing everywhere, and a belief on absorbing
            states of *any* factor is terminal, so every node would be.
    """
    A, B = _arrays(A, "A"), _arrays(B, "B")
    F, M = len(B), len(A)
    if F == 0 or M == 0:
        raise ModelError("from_pymdp: A and B must each hold at least one array")
    for f, b in enumerate(B):
        if b.ndim < 3:
            raise ModelError(f"B[{f}]: expected shape (S_f, *S_dependencies, U_f), got {b.shape}")
    sizes = [int(b.shape[0]) for b in B]
    fnames = list(factor_names) if factor_names is not None else [f"f{f}" for f in range(F)]
    mnames = list(modality_names) if modality_names is not None else [f"m{m}" for m in range(M)]
    if len(fnames) != F or len(mnames) != M:
        raise ModelError(f"from_pymdp: {len(fnames)} factor names for {F} factors / {len(mnames)} modality "
                         f"names for {M} modalities")
    Bdeps = [tuple(int(g) for g in d) for d in B_dependencies] if B_dependencies is not None else [(f,) for f in range(F)]
    Adeps = [tuple(int(g) for g in d) for d in A_dependencies] if A_dependencies is not None else [tuple(range(F))] * M
    if len(Bdeps) != F:
        raise ModelError(f"B_dependencies: expected {F} entries (one per factor), got {len(Bdeps)}")
    if len(Adeps) != M:
        raise ModelError(f"A_dependencies: expected {M} entries (one per modality), got {len(Adeps)}")
    for f, (b, deps) in enumerate(zip(B, Bdeps)):
        if any(not 0 <= g < F for g in deps):
            raise ModelError(f"B_dependencies[{f}] = {deps}: factor index out of range (there are {F})")
        want = (sizes[f], *[sizes[g] for g in deps])
        if tuple(b.shape[:-1]) != want:
            raise ModelError(f"B[{f}]: expected shape {want + ('U_f',)} (next state, dependencies, control), "
                             f"got {b.shape}")
    # the joint action set: product of the controlled factors' U_f, C order
    U_f = [int(b.shape[-1]) for b in B]
    controlled = [f for f in range(F) if U_f[f] > 1]
    joint = list(np.ndindex(*[U_f[f] for f in controlled])) if controlled else [()]
    cnames = []
    for f in range(F):
        given = None if control_names is None else control_names[f]
        if given is not None and len(given) != U_f[f]:
            raise ModelError(f"control_names[{f}]: {len(given)} names for U_{f} = {U_f[f]}")
        cnames.append([str(x) for x in given] if given is not None else [str(k) for k in range(U_f[f])])
    if len(controlled) == 1:
        actions = list(cnames[controlled[0]])
    elif controlled:
        actions = [",".join(f"{fnames[f]}={cnames[f][k]}" for f, k in zip(controlled, ju)) for ju in joint]
    else:
        actions = ["none"]
    transitions = []
    for f, (b, deps) in enumerate(zip(B, Bdeps)):
        bt = np.moveaxis(b, -1, 0)                                 # [U_f, S_f', *deps]
        if U_f[f] == 1:
            table = bt[0]                                          # action-independent
        else:
            j = controlled.index(f)
            table = np.stack([bt[ju[j]] for ju in joint])          # [U, S_f', *deps]
        transitions.append(Transition(f, torch.as_tensor(table, dtype=dtype), parents=deps))
    Cs = [None] * M if C is None else _arrays(C, "C")
    if len(Cs) != M:
        raise ModelError(f"C: expected {M} arrays (one per modality), got {len(Cs)}")
    mods = []
    for m, (a, deps) in enumerate(zip(A, Adeps)):
        if any(not 0 <= g < F for g in deps):
            raise ModelError(f"A_dependencies[{m}] = {deps}: factor index out of range (there are {F})")
        want = tuple(sizes[g] for g in deps)
        if a.ndim < 1 or tuple(a.shape[1:]) != want:
            raise ModelError(f"A[{m}]: expected shape ('O_m', {', '.join(map(str, want))}) (outcomes, "
                             f"dependencies {list(deps)}), got {a.shape}")
        c = Cs[m]
        if c is not None and c.ndim == 2:  # pymdp allows C[m] (O_m, T): a time-dependent preference
            if c.shape[1] != 1:
                raise ModelError(f"C[{mnames[m]}]: time-dependent preferences {c.shape} are not supported")
            c = c[:, 0]
        mods.append(Modality(mnames[m], int(a.shape[0]), torch.as_tensor(a, dtype=dtype), parents=deps, C=c))
    if D is None:
        Ds = [np.full(s, 1.0 / s) for s in sizes]
    else:
        Ds = _arrays(D, "D")
    if isinstance(absorbing, str):
        if absorbing != "auto":
            raise ModelError(f"absorbing: 'auto' or a list of per-factor masks, got {absorbing!r}")
        absorbing = [None if U_f[f] > 1 else np.zeros(sizes[f], dtype=bool) for f in range(F)]
    model = GenerativeModel(factors=[Factor(n, s) for n, s in zip(fnames, sizes)], actions=actions,
                            transitions=transitions, modalities=mods, D=Ds, E=E, absorbing=absorbing,
                            dtype=dtype, name=name)
    model.pymdp_control = {"U_f": U_f, "control_names": cnames}  # read back by to_pymdp
    return model


def to_pymdp(model: GenerativeModel, control_sizes: Optional[Sequence[int]] = None) -> dict:
    """The model as pymdp-layout arrays: ``{"A", "B", "C", "D", "A_dependencies", "B_dependencies"}``, and
    the names ``"factor_names"``, ``"modality_names"`` and ``"control_names"`` (per factor, its ``U_f``
    control states' names), so ``from_pymdp(**to_pymdp(m))`` keeps the action names.

    ``C[m]`` is exported as ``ln C`` (``log_softmax`` of the utilities: pymdp softmaxes it again, which
    leaves it unchanged). The joint action set is split into per-factor control states by
    ``control_sizes`` (the ``U_f``; default: what :func:`from_pymdp` recorded, else the whole action set
    on the one factor whose transition depends on the action). Raises :class:`ModelError` for what pymdp
    cannot hold: an action-dependent or pre-action modality, or several action-dependent factors
    without a product structure.
    """
    F = len(model.factors)
    U = model.num_actions
    if control_sizes is None and getattr(model, "pymdp_control", None) is not None:
        control_sizes = model.pymdp_control["U_f"]
    dep = [c.table.action_dependent for c in model.B]
    if control_sizes is None:
        if sum(dep) > 1:
            raise ModelError(f"to_pymdp: factors {[model.factors[f].name for f in range(F) if dep[f]]} all depend "
                             f"on the action; give control_sizes (U_f per factor, product = {U})")
        control_sizes = [U if dep[f] else 1 for f in range(F)]
        if not any(dep):
            control_sizes[0] = U
    control_sizes = [int(x) for x in control_sizes]
    if len(control_sizes) != F:
        raise ModelError(f"to_pymdp: control_sizes needs {F} entries (one per factor), got {len(control_sizes)}")
    controlled = [f for f in range(F) if control_sizes[f] > 1]
    if int(np.prod([control_sizes[f] for f in controlled])) != U:
        raise ModelError(f"to_pymdp: control_sizes {control_sizes} do not multiply to the {U} actions")
    joint = list(np.ndindex(*[control_sizes[f] for f in controlled])) if controlled else [()]
    B, Bdeps = [], []
    for f, cond in enumerate(model.B):
        d = cond.table.to_dense().numpy()                            # [U', S_f', P]
        d = d.reshape(d.shape[0], d.shape[1], *cond.sizes)           # [U', S_f', *deps]
        Uf = control_sizes[f]
        out = np.zeros((d.shape[1], *cond.sizes, Uf))
        if d.shape[0] == 1:                                          # action-independent: same for every u_f
            out[...] = d[0][..., None]
        else:
            filled = np.zeros(Uf, dtype=bool)
            for u in range(U):
                uf = joint[u][controlled.index(f)] if f in controlled else 0
                if filled[uf] and not np.allclose(out[..., uf], d[u]):
                    raise ModelError(f"to_pymdp: B[{model.factors[f].name}] is not a function of its own "
                                     f"control state under control_sizes {control_sizes} (joint action {u})")
                out[..., uf], filled[uf] = d[u], True
        B.append(out)
        Bdeps.append(list(cond.parents))
    A, C, Adeps = [], [], []
    for m, (mod, cond) in enumerate(zip(model.modalities, model.A)):
        if mod.pre_action:
            raise ModelError(f"to_pymdp: modality {mod.name!r} is pre-action (a reward R(s, u)); pymdp's A cannot "
                             f"hold it")
        if cond.table.action_dependent:
            raise ModelError(f"to_pymdp: modality {mod.name!r} depends on the action; pymdp's A cannot hold it")
        a = cond.table.to_dense().numpy()[0]
        A.append(a.reshape(a.shape[0], *cond.sizes))
        C.append(model.lnC[m].numpy().copy())
        Adeps.append(list(cond.parents))
    D = [d.numpy().copy() for d in model.D]
    return {"A": A, "B": B, "C": C, "D": D, "A_dependencies": Adeps, "B_dependencies": Bdeps,
            "factor_names": [f.name for f in model.factors], "modality_names": [m.name for m in model.modalities],
            "control_names": _control_names(model, control_sizes, controlled, joint)}


def _control_names(model: GenerativeModel, control_sizes: Sequence[int], controlled: Sequence[int],
                   joint: Sequence[tuple]) -> list[list[str]]:
    """Per factor, the names of its control states, read back from the joint action names: what
    :func:`from_pymdp` recorded; the action names themselves for a single controlled factor; for several,
    the ``label`` of each ``"name_f=label"`` part (as :func:`from_pymdp` writes them), else ``0, 1, ...``."""
    rec = getattr(model, "pymdp_control", None)
    if rec is not None and list(rec["U_f"]) == list(control_sizes):
        return [list(c) for c in rec["control_names"]]
    names = [[str(k) for k in range(n)] for n in control_sizes]
    if len(controlled) == 1:
        names[controlled[0]] = list(model.actions)
    elif controlled:
        parts = [a.split(",") for a in model.actions]
        if all(len(p) == len(controlled) and all("=" in x for x in p) for p in parts):
            found = [dict() for _ in controlled]
            for ju, p in zip(joint, parts):
                for j, x in enumerate(p):
                    found[j].setdefault(ju[j], set()).add(x.split("=", 1)[1])
            if all(len(v) == 1 for d in found for v in d.values()):
                for j, f in enumerate(controlled):
                    names[f] = [next(iter(found[j][k])) for k in range(control_sizes[f])]
    return names
