"""Train an amortised EFE network: ``python -m train.amortised --problem PROBLEM [problem options] ...``.

1. **Data** (:func:`train.data.generate`): seeded exact-AcT episodes; every tree node whose subtree got
   ``h = --horizon`` backups is an example ``(parent belief, action, belief, depth) -> (mean of the first h
   G_Delta backed up through it) / delta^tau`` (docs/amortised.md).
2. **Training** (:func:`fit`): an MLP (:class:`torchact.amortised.ValueNet`), Adam, MSE on standardised
   targets, a held-out split *by episode*; train and held-out losses go to TensorBoard
   (``loss/train``, ``loss/heldout``, ``rmse/heldout_nats``); the weights with the lowest held-out loss are kept.
3. **Checkpoint** (:func:`torchact.amortised.save_checkpoint`): ``--out PATH`` (+ ``PATH.json``), then use
   it with ``python -m torchact.run PROBLEM --evaluator amortised:PATH``.

Example: ``python -m train.amortised --problem tmaze --episodes 40 --sims 200 --out runs/tmaze.pt``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import torch

import problems as problem_registry
from torchact.amortised import TARGETS, ValueNet, save_checkpoint
from torchact.config import check_new_output, check_search_budget
from torchact.flags import add_problem_flags, add_search_flags, problem_options, search_options
from torchact.search_base import SearchConfig

from .data import NodeData, generate

__all__ = ["fit", "split", "main", "build_parser", "search_config"]


def split(data: NodeData, holdout: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Row indices ``(train, heldout)``: whole episodes go to the held-out side (at least one of each)."""
    eps = torch.unique(data.episode)
    if eps.numel() < 2:
        raise ValueError("a held-out split by episode needs data from at least 2 episodes")
    g = torch.Generator().manual_seed(seed)
    perm = eps[torch.randperm(eps.numel(), generator=g)]
    n_held = min(max(1, round(holdout * eps.numel())), eps.numel() - 1)
    held = torch.isin(data.episode, perm[:n_held])
    return (~held).nonzero().flatten(), held.nonzero().flatten()


def _loss(net: ValueNet, data: NodeData, y: torch.Tensor) -> torch.Tensor:
    """MSE in standardised units (so losses compare across problems)."""
    pred = net(data.dense, data.sparse)
    return (((pred - y) / net.y_std) ** 2).mean()


def fit(data: NodeData, *, target: str = "subtree", hidden: Sequence[int] = (128, 128), embed: int = 32,
        epochs: int = 200, lr: float = 3e-3, batch_size: int = 256, weight_decay: float = 1e-5, holdout: float = 0.2,
        seed: int = 0, own_weight: float = 1.0, writer=None, progress: bool = True) -> tuple[ValueNet, dict]:
    """Train a :class:`ValueNet` on ``data``; returns the net (best held-out weights) and a history dict.

    ``own_weight``: with ``target="hybrid"`` the net learns ``y - own_weight * G_exact``.
    history: ``train`` and ``heldout`` losses per epoch (standardised MSE), ``heldout_rmse`` (nats, error of
    the evaluator's value ``y``, whichever the target), ``baseline_rmse`` (predicting the training mean), ``n_train``, ``n_heldout``, ``best_epoch``.
    """
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    torch.manual_seed(seed)
    tr, ho = split(data, holdout, seed)
    dtr, dho = data.subset(tr), data.subset(ho)
    ytr, yho = dtr.target(target, own_weight), dho.target(target, own_weight)
    net = ValueNet(data.layout, hidden=hidden, embed=embed)
    net.y_mean.fill_(float(ytr.mean()))
    net.y_std.fill_(float(ytr.std()) if ytr.numel() > 1 and float(ytr.std()) > 1e-6 else 1.0)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)
    g = torch.Generator().manual_seed(seed)
    hist: dict = {"train": [], "heldout": [], "n_train": len(dtr), "n_heldout": len(dho)}
    best, best_state, best_epoch = math.inf, None, -1
    it = range(epochs)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="train", unit="epoch")
    for ep in it:
        net.train()
        perm = torch.randperm(len(dtr), generator=g)
        tot = 0.0
        for s in range(0, len(dtr), batch_size):
            rows = perm[s: s + batch_size]
            loss = _loss(net, dtr.subset(rows), ytr[rows])
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * rows.numel()
        sched.step()
        net.eval()
        with torch.no_grad():
            lho = float(_loss(net, dho, yho))
        ltr = tot / len(dtr)
        hist["train"].append(ltr)
        hist["heldout"].append(lho)
        if writer is not None:
            writer.add_scalar("loss/train", ltr, ep)
            writer.add_scalar("loss/heldout", lho, ep)
            writer.add_scalar("rmse/heldout_nats", math.sqrt(lho) * float(net.y_std), ep)
        if lho < best:
            best, best_epoch = lho, ep
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        if progress:
            it.set_postfix(train=f"{ltr:.4f}", heldout=f"{lho:.4f}")
    net.load_state_dict(best_state)
    net.eval()
    with torch.no_grad():
        err = net(dho.dense, dho.sparse) - yho
    hist["best_epoch"] = best_epoch
    hist["heldout_rmse"] = float(err.pow(2).mean().sqrt())
    hist["heldout_mae"] = float(err.abs().mean())
    y_tr, y_ho = dtr.y, dho.y
    hist["baseline_rmse"] = float((y_ho - y_tr.mean()).pow(2).mean().sqrt())  # predicting the mean of y
    hist["heldout_target_sd"] = float(y_ho.std()) if y_ho.numel() > 1 else 0.0
    return net, hist


def _sibling_sets(sib: torch.Tensor) -> list[torch.Tensor]:
    """Row indices of every sibling set with at least two rows."""
    ids, inv, cnt = torch.unique(sib, return_inverse=True, return_counts=True)
    order = torch.argsort(inv, stable=True)
    out = list(torch.split(order, cnt.tolist()))
    return [rows for i, rows in zip(ids.tolist(), out) if i >= 0 and rows.numel() >= 2]


def _centred(x: torch.Tensor, sib: torch.Tensor) -> torch.Tensor:
    """``x`` minus the mean of its sibling set (sets given by ``sib``)."""
    _, inv, cnt = torch.unique(sib, return_inverse=True, return_counts=True)
    mean = torch.zeros(cnt.numel(), dtype=x.dtype).index_add(0, inv, x) / cnt.to(x.dtype)
    return x - mean[inv]


def sibling_errors(data, err: torch.Tensor) -> dict:
    """How well a leaf ranks siblings (issue 27), in nats of ``V``, over ``data``'s sibling sets of two or more
    rows: the RMSE of ``err`` (prediction minus label) centred within each set (``sibling_rmse``), the sd of the
    labels centred the same way (``sibling_label_sd``: the error of a leaf that calls all siblings equal) and, for
    the residual form, the rollout leaf's centred error; ``{}`` without sets."""
    if data.sib is None:
        return {}
    sets = _sibling_sets(data.sib)
    if not sets:
        return {}
    rows = torch.cat(sets)
    sib = data.sib[rows]
    out = {"heldout_sibling_sets": len(sets), "heldout_sibling_rows": int(rows.numel()),
           "heldout_sibling_rmse_nats": float(_centred(err[rows], sib).pow(2).mean().sqrt()),
           "heldout_sibling_label_sd_nats": float(_centred(data.V[rows], sib).pow(2).mean().sqrt())}
    if data.base is not None:
        out["heldout_sibling_rollout_rmse_nats"] = float(_centred(data.base[rows] - data.V[rows], sib).pow(2).mean().sqrt())
    return out


def fit_leaf(data, net, *, h: torch.Tensor, dmax: int, epochs: int = 300, lr: float = 3e-3, batch_size: int = 128,
             weight_decay: float = 1e-5, holdout: float = 0.2, seed: int = 0, progress: bool = False,
             writer=None, resume: Optional[dict] = None, resume_out: Optional[dict] = None,
             pair_weight: float = 0.0, pair_sets: int = 32) -> dict:
    """Fit a :class:`torchact.amortised.LeafNet` to ``data.y`` (``V / h(r)``), MSE on standardised targets,
    held-out split by ``data.group``; keeps the weights of the best held-out epoch. Returns the summary, with
    the held-out error in nats of ``V`` next to the spread of the held-out targets (their sd, and the RMSE of
    predicting each ``r``'s training mean). ``resume_out`` (a dict) receives what continuing needs (the last
    epoch's weights, the optimizer's state, the epochs done, the best so far); ``resume``: such a record (training
    goes on for ``epochs`` more; the split and the standardisation are the same, being seeded by ``seed``).
    ``writer``: a TensorBoard ``SummaryWriter`` (``leaf/train_loss``, ``leaf/heldout_rmse_nats`` per epoch).
    ``pair_weight`` (issue 27; rows with sibling sets, ``data.sib``): every step adds ``pair_weight`` times the
    mean square of the errors *centred within their sibling set* (``pair_sets`` random training sets a step), a
    loss on the differences between siblings, which is what a leaf is used for (ranking them); the summary
    reports the held-out sibling-difference error whenever the data have sets."""
    g = torch.Generator().manual_seed(seed)
    groups = torch.unique(data.group)
    if groups.numel() < 2:
        raise ValueError(f"need at least 2 groups (episodes or distinct beliefs) to hold some out, got {groups.numel()}")
    perm = groups[torch.randperm(groups.numel(), generator=g)]
    n_out = max(1, int(round(holdout * groups.numel())))
    out = torch.isin(data.group, perm[:n_out])
    tr, te = data.subset((~out).nonzero().flatten()), data.subset(out.nonzero().flatten())
    net.y_mean.fill_(float(tr.y.mean()))
    sd = float(tr.y.std()) if len(tr) > 1 else 0.0
    net.y_std.fill_(sd if sd > 1e-3 else 1.0)  # near-constant targets: do not blow the loss up by 1 / sd
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    first = 0
    if resume is not None:
        net.load_state_dict(resume["last_state_dict"])
        opt.load_state_dict(resume["optimizer"])
        first = int(resume["epochs_done"])

    def pred(d):
        return net(d.glob, d.rock)

    def v_err(d) -> torch.Tensor:
        with torch.no_grad():
            return pred(d).double() * h[dmax - d.remaining] + (0 if d.base is None else d.base) - d.V

    sets = [] if tr.sib is None else _sibling_sets(tr.sib)
    if pair_weight > 0 and not sets:
        raise ValueError("pair_weight needs rows with sibling sets (self-play rows with r = d_max - 1)")

    def pair_loss() -> torch.Tensor:
        pick = torch.randperm(len(sets), generator=g)[:pair_sets]
        rows = torch.cat([sets[int(i)] for i in pick])
        b = tr.subset(rows)
        return _centred(((pred(b) - b.y) / net.y_std), b.sib).pow(2).mean()

    best, best_state, best_epoch, curve = math.inf, None, -1, []
    if resume is not None:
        best, best_epoch, curve = float(resume["best_rmse"]), int(resume["best_epoch"]), list(resume["curve"])
        best_state = resume["best_state_dict"]
    for epoch in range(first, first + epochs):
        net.train()
        order = torch.randperm(len(tr), generator=g)
        total = 0.0
        for i in range(0, len(tr), batch_size):
            b = tr.subset(order[i: i + batch_size])
            loss = (((pred(b) - b.y) / net.y_std) ** 2).mean()
            if pair_weight > 0:
                loss = loss + pair_weight * pair_loss()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        net.eval()
        rmse = float(v_err(te).pow(2).mean().sqrt())
        curve.append(rmse)
        if writer is not None:
            writer.add_scalar("leaf/train_loss", total / len(tr), epoch)
            writer.add_scalar("leaf/heldout_rmse_nats", rmse, epoch)
        if rmse < best:
            best, best_epoch = rmse, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        if progress and epoch % 50 == 0:
            print(f"epoch {epoch}: held-out RMSE {rmse:.4f} nats", file=sys.stderr)
    if resume_out is not None:
        resume_out.update(last_state_dict={k: v.clone() for k, v in net.state_dict().items()},
                          optimizer=opt.state_dict(), epochs_done=first + epochs, best_rmse=best,
                          best_epoch=best_epoch, curve=curve, best_state_dict=best_state)
    net.load_state_dict(best_state)
    net.eval()
    e = v_err(te)
    per_r = {int(r): float(tr.V[tr.remaining == r].mean()) for r in torch.unique(tr.remaining)}
    base = torch.tensor([per_r.get(int(r), float(tr.V.mean())) for r in te.remaining], dtype=torch.float64)
    extra = {}
    if te.base is not None:  # the residual form: how well the rollout leaf alone predicts the labels
        extra["heldout_rollout_rmse_nats"] = float((te.base - te.V).pow(2).mean().sqrt())
    extra.update(sibling_errors(te, e))
    return {**extra,"examples": len(data), "n_train": len(tr), "n_heldout": len(te), "groups": int(groups.numel()),
            "heldout_groups": n_out, "heldout_group_ids": sorted(int(x) for x in perm[:n_out]), "heldout_rmse_nats": float(e.pow(2).mean().sqrt()),
            "heldout_mae_nats": float(e.abs().mean()), "heldout_max_abs_nats": float(e.abs().max()),
            "heldout_target_sd_nats": float(te.V.std()) if len(te) > 1 else 0.0,
            "heldout_per_r_mean_rmse_nats": float((base - te.V).pow(2).mean().sqrt()),
            "train_rmse_nats": float(v_err(tr).pow(2).mean().sqrt()), "best_epoch": best_epoch,
            "epochs": first + epochs, "curve_every_10": curve[::10], "heldout_rmse_per_epoch": curve}


def build_parser(problem: str = "tmaze") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.amortised",
                                description="Generate AcT search data and train an amortised EFE network.")
    p.add_argument("--problem", default="tmaze", help=f"problem ({', '.join(problem_registry.names())})")
    d = p.add_argument_group("data (exact AcT episodes)")
    d.add_argument("--episodes", type=int, default=20, help="episodes of data (default 20)")
    d.add_argument("--seed", type=int, default=1000, help="episode i uses seed + i (default 1000, apart from "
                                                          "the benchmarks' 0..)")
    d.add_argument("--horizon", type=int, default=4,
                   help="h: the target is the mean of the first h backups through a node, so one evaluation "
                        "stands for h exact simulations (default 4); 0: the final running mean of nodes with "
                        ">= --n-min visits")
    d.add_argument("--n-min", type=int, default=4, help="with --horizon 0: keep nodes with at least this many "
                                                        "visits (default 4)")
    d.add_argument("--explore", type=float, default=0.1, help="probability of a random root action (default 0.1)")
    d.add_argument("--max-steps", type=int, default=None, help="episode length cap (default: the problem's)")
    d.add_argument("--data", default=None, help="cache file for the dataset (.pt): reused when it exists")
    d.add_argument("--also-data", nargs="+", default=(), metavar="PATH",
                   help="more cached datasets (of the same problem) to train on; their episodes are renumbered")
    t = p.add_argument_group("training")
    t.add_argument("--target", choices=TARGETS + ("leaf",), default="subtree",
                   help="subtree: the node's path-integrated value; hybrid: exact G / horizon + the learned rest; "
                        "leaf: the sophisticated search's leaf value V (see --labels)")
    lf = p.add_argument_group("--target leaf (the sophisticated search's leaf value, issue 17)")
    lf.add_argument("--labels", choices=("search", "exhaustive", "solve"), default="search",
                    help="label each leaf by a deep sophisticated search from it (--label-sims), by the "
                         "exhaustive recursion (tractable on the T-maze and Tiger), or by the same recursion's "
                         "value from the zero-leaf deepening search run until solved (solve: exact, and fast "
                         "where beliefs recur, e.g. Tiger)")
    lf.add_argument("--label-sims", type=int, default=2000, help="simulations of a label search (default 2000)")
    lf.add_argument("--per-decision", type=int, default=2, help="leaves labelled per decision (default 2)")
    lf.add_argument("--mix", type=int, default=0,
                    help="per labelled leaf, this many convex mixtures (weight U(0,1)) of it with an earlier leaf "
                         "belief, labelled the same way: coverage between the few beliefs a T-maze meets "
                         "(dense beliefs only; default 0)")
    lf.add_argument("--every-depth", action="store_true",
                    help="label every drawn leaf belief at every remaining horizon r = 1..d_max, not only at its "
                         "own (coverage of (belief, r) pairs; issue 27's Tiger diagnosis)")
    lf.add_argument("--split", choices=("episode", "belief"), default="episode",
                    help="held-out unit: episodes (layouts), or distinct beliefs")
    lf.add_argument("--random-layouts", action="store_true",
                    help="rocksample: episode i on random layout seed --seed + i (one network for all layouts)")
    sp = p.add_argument_group("--target leaf --selfplay (issue 27: the search's own values, python -m train.selfplay)")
    sp.add_argument("--selfplay", default=None, metavar="JSONL",
                    help="train on self-play labels (size-free RockSample features) instead of generating data")
    sp.add_argument("--kinds", default="root,node,child",
                    help="which self-play rows: root, node, child (train.selfplay --siblings), mc (train.selfplay "
                         "--mc: realised values-to-go), comma-separated (default root,node,child)")
    sp.add_argument("--pair-weight", type=float, default=0.0,
                    help="weight of the loss on sibling differences (errors centred within the root's children "
                         "of one search; issue 27; default 0)")
    sp.add_argument("--min-visits", type=float, default=0.0, help="self-play rows with at least this many visits")
    sp.add_argument("--residual", action="store_true",
                    help="learn the correction to the rollout leaf (V = rollout + learned), not V itself")
    sp.add_argument("--resume", default=None, metavar="CKPT",
                    help="continue training from this checkpoint (its weights, optimizer and epoch count)")
    t.add_argument("--hidden", default="128,128", help="hidden widths, comma-separated (default 128,128)")
    t.add_argument("--activation", default="SiLU", choices=("SiLU", "ReLU"),
                   help="--selfplay: the leaf network's hidden activation (default SiLU; ReLU is cheaper at the leaves)")
    t.add_argument("--embed", type=int, default=32, help="embedding width for sparse factors (default 32)")
    t.add_argument("--epochs", type=int, default=150)
    t.add_argument("--lr", type=float, default=3e-3)
    t.add_argument("--batch-size", type=int, default=256)
    t.add_argument("--weight-decay", type=float, default=1e-5)
    t.add_argument("--holdout", type=float, default=0.2, help="fraction of episodes held out (default 0.2)")
    t.add_argument("--train-seed", type=int, default=0)
    o = p.add_argument_group("output")
    o.add_argument("--out", required=True, help="checkpoint path (PATH and PATH.json are written)")
    o.add_argument("--overwrite", action="store_true", help="replace an existing --out (and its PATH.json)")
    o.add_argument("--logdir", default=None, help="TensorBoard directory (default runs/amortised/NAME__seed__time)")
    o.add_argument("--threads", type=int, default=None)
    o.add_argument("--quiet", action="store_true")
    add_search_flags(p, ("sims", "batch", "delta", "epsilon", "root_action"),
                     title="data search (default: the problem's)")
    add_problem_flags(p, problem)
    return p


def search_config(problem, args, search: str = "paper") -> SearchConfig:
    """The data searches' config: the search flags, then the problem's defaults (200 simulations where it has
    none), the mean backup; the paper search, whose tree the node targets are read from (train/data.py), or
    the sophisticated one for the leaf targets (its absorbing rule resolved for it)."""
    opts = dataclasses.replace(search_options(args), backup="mean", search=search)
    return opts.resolve({"simulations": 200, **problem.defaults, "seconds": None})


def _load_data(parser: argparse.ArgumentParser, path: str) -> NodeData:
    """A cached dataset, or one ``error:`` line naming the file (never torch's weights_only advice)."""
    from torchact.amortised import load_failure

    try:
        return NodeData.from_dict(torch.load(path, map_location="cpu", weights_only=True))
    except FileNotFoundError:
        parser.error(f"dataset {path!r} does not exist")
    except Exception as e:  # noqa: BLE001 - any unpickling or layout failure is a bad file
        parser.error(f"dataset {path!r} is not a torchact dataset ({load_failure(e)})")


def _written(parser, path: str, save, *args, **kw) -> None:
    """``save(*args, **kw)``; a file that cannot be written (``/dev/full``, a full disk) is one error line."""
    try:
        save(*args, **kw)
    except (OSError, RuntimeError) as e:  # torch.save reports a failed write as a RuntimeError
        parser.error(f"--out {path}: cannot write the checkpoint ({(str(e).splitlines() or [type(e).__name__])[0]})")


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--problem", default="tmaze")
    known, _ = pre.parse_known_args(argv)
    parser = build_parser(known.problem)
    args = parser.parse_args(argv)
    try:
        problem_registry.spec(args.problem)
    except problem_registry.UnknownProblem as e:
        parser.error(str(e))
    if args.threads:
        torch.set_num_threads(args.threads)
    popts = problem_options(args)
    for name in ("episodes", "epochs", "batch_size", "embed"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    if not 0 < args.holdout < 1:
        parser.error(f"--holdout must be in (0, 1), got {args.holdout}")
    if args.horizon < 0 or args.n_min < 1:
        parser.error("--horizon must be >= 0 and --n-min >= 1")
    if not (math.isfinite(args.lr) and args.lr > 0) or not math.isfinite(args.explore) or not 0 <= args.explore <= 1:
        parser.error("--lr must be a finite number > 0 and --explore in [0, 1]")
    try:  # before any work: never replace a file (a .pomdp model, another checkpoint) unasked
        check_new_output(args.out, overwrite=args.overwrite, companions=[args.out + ".json"])
    except ValueError as e:
        parser.error(str(e))
    try:
        problem = problem_registry.make(args.problem, **popts)
        config = search_config(problem, args)
        check_search_budget(problem.model, config)  # depth from delta/eps, batch, nodes (torchact.config)
        hidden = tuple(int(h) for h in args.hidden.split(",") if h)
        if not hidden or min(hidden) < 1:
            raise ValueError(f"--hidden {args.hidden!r}: give positive widths, e.g. 128,128")
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    show = not args.quiet
    if args.target == "leaf":
        return _main_leaf(parser, args, problem, popts, hidden, show)
    t0 = time.perf_counter()
    if args.data and Path(args.data).is_file():
        data = _load_data(parser, args.data)
        gen_seconds = 0.0
    else:
        data = generate(problem, config, episodes=args.episodes, seed=args.seed, n_min=args.n_min,
                        horizon=args.horizon or None,
                        explore=args.explore, max_steps=args.max_steps, progress=show)
        gen_seconds = time.perf_counter() - t0
        if args.data:
            Path(args.data).parent.mkdir(parents=True, exist_ok=True)
            torch.save(data.to_dict(), args.data)
    for extra in args.also_data:
        more = _load_data(parser, extra)
        if more.layout != data.layout:
            parser.error(f"--also-data {extra}: feature layout {more.layout} differs from {data.layout}")
        more.episode = more.episode + int(data.episode.max()) + 1
        data = NodeData.concat([data, more])
    from torch.utils.tensorboard import SummaryWriter
    logdir = args.logdir or f"runs/amortised/{args.problem}__{args.seed}__{int(time.time())}"
    writer = SummaryWriter(logdir)
    hp = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in vars(args).items()}
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in hp.items()))
    t1 = time.perf_counter()
    if args.target == "hybrid" and not args.horizon:
        parser.error("--target hybrid needs a --horizon (the node's own backup has weight 1 / horizon)")
    own = 1.0 / args.horizon if args.target == "hybrid" else 1.0
    net, hist = fit(data, target=args.target, hidden=hidden, embed=args.embed, epochs=args.epochs, lr=args.lr,
                    batch_size=args.batch_size, weight_decay=args.weight_decay, holdout=args.holdout,
                    seed=args.train_seed, own_weight=own,
                    writer=writer, progress=show)
    train_seconds = time.perf_counter() - t1
    writer.close()
    summary = {"examples": len(data), "n_train": hist["n_train"], "n_heldout": hist["n_heldout"],
               "heldout_rmse": hist["heldout_rmse"], "heldout_mae": hist["heldout_mae"],
               "baseline_rmse": hist["baseline_rmse"], "heldout_target_sd": hist["heldout_target_sd"],
               "first_heldout_loss": hist["heldout"][0], "best_heldout_loss": min(hist["heldout"]),
               "best_epoch": hist["best_epoch"], "data_seconds": gen_seconds, "train_seconds": train_seconds}
    _written(parser, args.out, save_checkpoint, args.out, net, target=args.target, problem=problem, own_weight=own,
             search={**config.to_dict(), "horizon": args.horizon or None, "n_min": args.n_min,
                     "explore": args.explore, "episodes": args.episodes, "seed": args.seed},
             extra={"training": summary, "logdir": logdir})
    print(json.dumps({"checkpoint": args.out, **summary}))
    return 0


def _main_leaf(parser, args, problem, popts: dict, hidden: tuple, show: bool) -> int:
    """``--target leaf``: leaf data from sophisticated-search episodes, a LeafNet, a leaf checkpoint."""
    import dataclasses

    from torchact.amortised import leaf_features_for, leaf_net_for, save_leaf_checkpoint
    from torchact.sophisticated import horizon_weights

    from .data import LeafData, generate_leaves

    if args.selfplay:
        return _main_selfplay(parser, args, problem, hidden, show)
    if args.random_layouts and args.problem != "rocksample":
        parser.error("--random-layouts is for --problem rocksample")
    if args.per_decision < 1 or args.label_sims < 1:
        parser.error("--per-decision and --label-sims must be positive integers")
    config = search_config(problem, args, search="sophisticated")
    label_cfg = dataclasses.replace(config, simulations=args.label_sims)

    def make_problem(ep: int):
        if not args.random_layouts:
            return problem
        return problem_registry.make(args.problem, **{**popts, "layout": "random", "layout_seed": args.seed + ep})

    t0 = time.perf_counter()
    if args.data and Path(args.data).is_file():
        data = LeafData.from_dict(torch.load(args.data, map_location="cpu", weights_only=True))
        gen_seconds = 0.0
    else:
        data = generate_leaves(make_problem, config, label_cfg, episodes=args.episodes, seed=args.seed,
                               per_decision=args.per_decision, mix=args.mix, method=args.labels,
                               every_depth=args.every_depth, explore=args.explore, max_steps=args.max_steps,
                               split=args.split, progress=show)
        gen_seconds = time.perf_counter() - t0
        if args.data:
            Path(args.data).parent.mkdir(parents=True, exist_ok=True)
            torch.save(data.to_dict(), args.data)
    feats = leaf_features_for(make_problem(0), config.max_depth)
    torch.manual_seed(args.train_seed)
    net = leaf_net_for(feats, hidden)
    t1 = time.perf_counter()
    summary = fit_leaf(data, net, h=torch.from_numpy(horizon_weights(config.delta, config.max_depth)),
                       dmax=config.max_depth, epochs=args.epochs, lr=args.lr, batch_size=args.batch_size,
                       weight_decay=args.weight_decay, holdout=args.holdout, seed=args.train_seed, progress=show)
    summary.update(data_seconds=gen_seconds, train_seconds=time.perf_counter() - t1)
    data_desc = {"episodes": args.episodes, "seed": args.seed, "acting_simulations": config.simulations,
                 "labels": args.labels, "label_simulations": args.label_sims if args.labels == "search" else None,
                 "per_decision": args.per_decision, "mix": args.mix, "every_depth": args.every_depth, "explore": args.explore, "split": args.split,
                 "layout_seeds": ([args.seed, args.seed + args.episodes - 1] if args.random_layouts else None)}
    _written(parser, args.out, save_leaf_checkpoint, args.out, net, feats, problem=make_problem(0), config=config,
             layout_free=args.random_layouts, extra={"data": data_desc, "training": summary})
    print(json.dumps({"checkpoint": args.out, **data_desc, **summary}))
    return 0


def _main_selfplay(parser, args, problem, hidden: tuple, show: bool) -> int:
    """``--target leaf --selfplay JSONL``: a size-free RockSample leaf network (``rocksample-steps`` features,
    a set encoder with mean and sum pooling) on the search's own backed-up values; TensorBoard curves, the
    held-out error per epoch, ``--resume``."""
    from torch.utils.tensorboard import SummaryWriter

    from torchact.amortised import (CheckpointError, RockStepFeatures, leaf_net_for, load_leaf_checkpoint,
                                    save_leaf_checkpoint)
    from torchact.sophisticated import horizon_weights

    from .data import selfplay_leaves

    if args.problem != "rocksample":
        parser.error("--selfplay is for --problem rocksample (train.selfplay's labels)")
    kinds = tuple(x for x in args.kinds.split(",") if x)
    if not kinds or set(kinds) - {"root", "node", "child", "mc"}:
        parser.error(f"--kinds {args.kinds!r}: give some of root, node, child, mc (comma-separated)")
    if args.pair_weight < 0:
        parser.error(f"--pair-weight must be >= 0, got {args.pair_weight}")
    config = search_config(problem, args, search="sophisticated")
    try:
        data = selfplay_leaves(args.selfplay, max_depth=config.max_depth, delta=config.delta, kinds=kinds,
                               min_visits=args.min_visits, residual_config=config if args.residual else None,
                               c=problem.params.get("c"))
    except FileNotFoundError:
        parser.error(f"--selfplay {args.selfplay!r} does not exist")
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        parser.error(f"--selfplay {args.selfplay!r}: {e}")
    feats = RockStepFeatures.for_problem(problem, config.max_depth)
    resume = None
    if args.resume:
        try:
            old = load_leaf_checkpoint(args.resume, problem, config=config)
        except CheckpointError as e:
            parser.error(str(e))
        blob = torch.load(args.resume, map_location="cpu", weights_only=True)
        if "resume" not in blob:
            parser.error(f"--resume {args.resume!r}: the checkpoint holds no training state (not resumable)")
        resume = blob["resume"]
        a = old.meta["architecture"]
        hidden = tuple(a["hidden"])
        net = old.net
        net.load_state_dict(resume["last_state_dict"])
    else:
        torch.manual_seed(args.train_seed)
        net = leaf_net_for(feats, hidden, activation=args.activation)
    logdir = args.logdir or f"runs/amortised/selfplay__{args.train_seed}__{int(time.time())}"
    writer = SummaryWriter(logdir)
    state: dict = {}
    t1 = time.perf_counter()
    try:
        summary = fit_leaf(data, net, h=torch.from_numpy(horizon_weights(config.delta, config.max_depth)),
                           dmax=config.max_depth, epochs=args.epochs, lr=args.lr, batch_size=args.batch_size,
                           weight_decay=args.weight_decay, holdout=args.holdout, seed=args.train_seed, progress=show,
                           writer=writer, resume=resume, resume_out=state, pair_weight=args.pair_weight)
    except ValueError as e:
        parser.error(f"--selfplay {args.selfplay!r}: {e}")
    finally:
        writer.close()
    summary.update(train_seconds=time.perf_counter() - t1, logdir=logdir, resumed_from=args.resume)
    seeds = sorted({int(x) for x in data.group.tolist()})
    data_desc = {"selfplay": args.selfplay, "kinds": list(kinds), "min_visits": args.min_visits, "residual": args.residual,
                 "pair_weight": args.pair_weight,
                 "episodes": len(seeds), "layout_seeds": [seeds[0], seeds[-1]], "labels": "selfplay"}
    _written(parser, args.out, save_leaf_checkpoint, args.out, net, feats, problem=problem, config=config,
             layout_free=True, extra={"data": data_desc, "training": summary,
                                      "form": "residual-rollout" if args.residual else "value",
                                      "training_search": {"rollout": config.rollout,
                                                          "rollout_depth": config.rollout_depth}}, resume=state)
    print(json.dumps({"checkpoint": args.out, **data_desc,
                      **{k: v for k, v in summary.items() if k not in ("heldout_rmse_per_epoch", "curve_every_10")}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
