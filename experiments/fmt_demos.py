"""Demonstrations from space-time FMT* for the rule-residual actor: teachers, demos, cloning.

Three subcommands (docs/results/learning.md):

* ``teachers``: fly FMT* teachers (:class:`torchrl_maf.training.demonstrations.FMTTeacher`,
  modes ``fmt``, ``mix``, ``mix-ok``) behind a filter on the held-out protocol, through
  ``experiments/learning_eval.py`` (the same table, cached JSONs, paired differences);
* ``record``: fly a teacher behind MAF-Net on training scenarios (seeds of the training env,
  never 4242, 1000 or 2026) and save, per active aircraft-step, the actor's input and the
  teacher's intent;
* ``bc``: clone the demonstrations into the rule-residual actor of ``algorithm=iddpg_rr``
  (same network), optionally with DAgger rounds (the student flies, the teacher labels),
  and export a policy file that ``torchrl-maf evaluate --methods policy:PATH`` flies.

    python experiments/fmt_demos.py teachers --modes mix,mix-ok \\
        --out docs/results/learning/paper-n8
    python experiments/fmt_demos.py record --mode mix --seed 0 --episodes 1000 \\
        --out runs/demos/mix_s0.pt
    python experiments/fmt_demos.py bc --demos runs/demos/mix_s0.pt,... --seed 0 \\
        --out docs/results/learning/training/bc_fmt_mix_s0
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from torchrl_maf._text import ArgumentParser  # noqa: E402

#: the held-out and tuning seeds, never flown for demonstrations
_RESERVED = (4242, 1000, 2026)
#: the network of ``algorithm=iddpg_rr`` at the recipe's defaults (network.num_cells, depth)
_NET = {"num_cells": 128, "depth": 2}


def _fmt_options(items: list[str]) -> dict[str, float]:
    """``["storm_margin_nm=6"]`` -> ``{"storm_margin_nm": 6.0}`` (FMTPolicy options)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            sys.exit(f"--fmt {item!r}: expected KEY=VALUE")
        out[key] = float(value)
    return out


def _register_teachers(modes: list[str], options: dict | None = None) -> list[str]:
    """Register ``fmt-MODE`` evaluation methods (each a fresh teacher per env); FMT* options
    other than the defaults are part of the name (``fmt-mix@storm_margin_nm=6``)."""
    from torchrl_maf.evaluation import register_method
    from torchrl_maf.training.demonstrations import FMTTeacher

    options = dict(options or {})
    suffix = "".join(f"@{k}={v:g}" for k, v in options.items())
    names = []
    for mode in modes:

        def factory(env, mode=mode):
            if mode == "hindsight":
                raise ValueError("fmt-hindsight is flown by fmt_demos.py teachers only")
            return FMTTeacher(config=env.config, mode=mode, **options)

        name = f"fmt-{mode}{suffix}"
        factory.__name__ = name
        register_method(name, factory, overwrite=True)
        names.append(name)
    return names


def _hindsight_result(args, name: str) -> None:
    """Fly the hindsight teacher on the protocol's scenarios and cache its result JSON where
    learning_eval.py reads it (it needs the scenarios, which a method factory never sees)."""
    import numpy as np
    from learning_eval import _file

    from torchrl_maf.evaluation import EvaluationResult, evaluate
    from torchrl_maf.filters import make_filter
    from torchrl_maf.training.demonstrations import FMTTeacher, _env_at, hindsight_choice

    method = f"{name}+{args.filter}"
    path = _file(Path(args.out), method)
    if path.is_file() and not args.again:
        res = EvaluationResult.load(path)
        if (res.seed, res.n_runs, res.preset) == (args.seed, args.runs, args.preset):
            return
    cfg = _config(args.preset)
    filt = make_filter(args.filter, config=cfg)
    state = np.random.default_rng(args.seed).bit_generator.state  # the protocol's stream
    teacher = FMTTeacher(config=cfg, mode="pick")
    teacher.use_fmt = hindsight_choice(cfg, filt, num_envs=args.runs, state=state)
    env = _env_at(cfg, args.runs, state)
    res = evaluate(lambda td: filt(teacher(td)), env=env, method=method, record_runs=())
    res.seed, res.preset = args.seed, args.preset
    res.extra["hindsight_fmt_aircraft"] = int(teacher.use_fmt.sum())
    path.parent.mkdir(parents=True, exist_ok=True)
    res.save(path)


def _teachers(args) -> int:
    import learning_eval

    modes = args.modes.split(",")
    options = _fmt_options(args.fmt)
    if options and "hindsight" in modes:
        sys.exit("--fmt: the hindsight teacher flies FMT*'s defaults only")
    names = _register_teachers([m for m in modes if m != "hindsight"], options)
    if "hindsight" in modes:  # cached now; the registered name is never flown by the table
        _hindsight_result(args, "fmt-hindsight")
        names += _register_teachers(["hindsight"])
    argv = ["--out", args.out, "--preset", args.preset, "--runs", str(args.runs)]
    argv += ["--seed", str(args.seed)] + (["--again"] if args.again else [])
    for name in names:
        label = name.replace("@", " ").replace("=", " ")  # "LABEL=METHOD": no '=' in LABEL
        label = f"teacher {label} behind {args.filter}" if args.filter != "identity" else label
        method = f"{name}+{args.filter}" if args.filter != "identity" else name
        argv += ["--variant", f"{label}={method}"]
    return learning_eval.main(argv)


def _config(preset: str):
    from torchrl_maf.envs.storm_airspace_env import make_config

    return make_config(None, preset=preset)


def _actor(cfg, residual_deg: float):
    """The rule-residual actor ``algorithm=iddpg_rr`` builds (shared, any aircraft count)."""
    from storm_airspace import obs_layout

    from torchrl_maf.modules import make_actor

    lay = obs_layout(cfg)
    kwargs = dict(
        obs_dim=lay["active"].stop,
        n_agents=int(cfg.n_aircraft),
        share_params=True,
        mask_bins=int(cfg.n_probes),
        rule_residual_deg=float(residual_deg),
        heading_index=lay["heading"].start,
        exit_index=lay["exit_bearing_rel"].start,
        max_turn_deg=float(cfg.max_turn_deg),
        **_NET,
    )
    return make_actor(any_agent_count=True, **kwargs), kwargs


def _record(args) -> int:
    import torch

    from torchrl_maf.filters import make_filter
    from torchrl_maf.training.demonstrations import FMTTeacher, record_demonstrations

    if args.seed in _RESERVED:
        sys.exit(f"--seed {args.seed} is a held-out or tuning seed {_RESERVED}; use another")
    cfg = _config(args.preset)
    torch.set_num_threads(1)
    tic = time.perf_counter()
    hindsight = args.mode == "hindsight"
    demos = record_demonstrations(
        FMTTeacher(
            config=cfg, mode="pick" if hindsight else args.mode, residual_deg=args.residual_deg
        ),
        make_filter(args.filter, config=cfg),
        config=cfg,
        episodes=args.episodes,
        seed=args.seed,
        num_envs=args.num_envs,
        hindsight=hindsight,
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "demos": demos.to_dict(),
            "mode": args.mode,
            "seed": args.seed,
            "episodes": args.episodes,
            "preset": args.preset,
            "residual_deg": args.residual_deg,
        },
        args.out,
    )
    i = demos["intent"]
    print(
        f"{args.out}: {demos.shape[0]} aircraft-steps from {args.episodes} episodes in "
        f"{time.perf_counter() - tic:.0f} s; intent != 0 on {100 * float((i != 0).float().mean()):.1f} %"
        f", |intent| mean {float(i.abs().mean()):.3f}"
    )
    return 0


def _load_demos(paths: list[str]):
    import torch
    from tensordict import TensorDict

    parts, modes = [], []
    for p in paths:
        d = torch.load(p, weights_only=False)
        parts.append(TensorDict(d["demos"], batch_size=[d["demos"]["intent"].shape[0]]))
        modes.append(d["mode"])
    return torch.cat(parts), modes


def _bc(args) -> int:
    import torch

    from torchrl_maf.evaluation import evaluate
    from torchrl_maf.filters import make_filter
    from torchrl_maf.policies import export_policy
    from torchrl_maf.training.demonstrations import (
        FMTTeacher,
        fit_intent,
        record_demonstrations,
    )

    cfg = _config(args.preset)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    demos, demo_modes = _load_demos(args.demos.split(","))
    actor, kwargs = _actor(cfg, args.residual_deg)
    net = actor[0].module
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    tic = time.perf_counter()

    def fit(round_: int) -> None:
        losses = fit_intent(
            net, demos, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
            seed=args.seed + 101 * round_,
        )  # fmt: skip
        rows.append({"round": round_, "samples": int(demos.shape[0]), "loss": losses[-1]})
        print(f"round {round_}: {demos.shape[0]} samples, loss {losses[0]:.4f} -> {losses[-1]:.4f}"
              f" ({time.perf_counter() - tic:.0f} s)", flush=True)  # fmt: skip

    fit(0)
    filt = make_filter("maf", config=cfg)
    for r in range(1, args.dagger + 1):  # the student flies, the teacher labels
        seed = args.dagger_seed + r
        if seed in _RESERVED:
            sys.exit(f"DAgger seed {seed} is a held-out or tuning seed {_RESERVED}")
        student = actor.eval()
        hindsight = args.mode == "hindsight"
        teacher = FMTTeacher(
            config=cfg, mode="pick" if hindsight else args.mode, residual_deg=args.residual_deg
        )
        with torch.no_grad():
            new = record_demonstrations(
                teacher, filt, config=cfg, episodes=args.dagger_episodes, seed=seed,
                num_envs=args.num_envs, student=student, beta=args.beta, hindsight=hindsight,
            )  # fmt: skip
        demos = torch.cat([demos, new])
        actor.train()
        fit(r)
    actor.eval()
    for p in actor.parameters():
        p.requires_grad_(False)
    info = {
        "algorithm": "bc_fmt", "demo_modes": demo_modes, "demos": args.demos,
        "dagger_mode": args.mode if args.dagger else None, "seed": args.seed,
        "epochs": args.epochs, "dagger": args.dagger, "dagger_episodes": args.dagger_episodes,
        "beta": args.beta, "rounds": rows,
    }  # fmt: skip
    if args.check_runs:  # a quick look on seed 1000 (the recipe's periodic evaluation seed)
        from tensordict.nn import TensorDictSequential

        res = evaluate(
            TensorDictSequential(actor, filt), preset=args.preset, n_runs=args.check_runs,
            seed=1000, record_runs=(),
        )  # fmt: skip
        info["eval_seed1000"] = {k: res.rate(k) for k in ("reached", "aircraft_los", "storm_los")}
        print(f"seed 1000, {args.check_runs} runs: {info['eval_seed1000']}")
    export_policy(
        out / "policy.pt", actor=actor, actor_kwargs=kwargs, filter_name="maf", filt=filt,
        env_config=cfg.to_dict(), filter_options={"escape": True}, info=info,
    )  # fmt: skip
    (out / "bc.json").write_text(json.dumps(info, indent=1) + "\n")
    print(f"wrote {out / 'policy.pt'}")
    return 0


def _score(args) -> int:
    """How well a cloned actor names the teacher's intent on demonstrations it did not see."""
    import torch

    from torchrl_maf.policies import load_policy

    demos, modes = _load_demos(args.demos.split(","))
    net = load_policy(args.policy).actor[0].module
    with torch.no_grad():
        pred = torch.cat(
            [
                net(demos["observation"][k : k + 65536], demos["action_mask"][k : k + 65536])
                for k in range(0, demos.shape[0], 65536)
            ]
        )
    t = demos["intent"]
    off = t != 0  # the aircraft-steps where the teacher leaves the rule
    out = {
        "policy": args.policy,
        "demos": args.demos,
        "demo_modes": modes,
        "samples": int(t.numel()),
        "teacher_intent_mean_square": float(t.pow(2).mean()),
        "mse": float((pred - t).pow(2).mean()),
        "teacher_off_rule_share": float(off.float().mean()),
        "off_rule_student_abs_intent_mean": float(pred[off].abs().mean()),
        "off_rule_teacher_abs_intent_mean": float(t[off].abs().mean()),
        "off_rule_same_side_share": float(((pred[off] * t[off]) > 0).float().mean()),
        "on_rule_student_abs_intent_mean": float(pred[~off].abs().mean()),
    }
    print(json.dumps(out, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="experiments/fmt_demos.py", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("teachers", help="fly teachers on the held-out protocol")
    t.add_argument("--modes", default="fmt,mix,mix-ok")
    t.add_argument("--filter", default="maf")
    t.add_argument("--preset", default="paper-n8")
    t.add_argument("--runs", type=int, default=300)
    t.add_argument("--seed", type=int, default=4242)
    t.add_argument("--out", required=True)
    t.add_argument("--again", action="store_true")
    t.add_argument("--fmt", action="append", default=[], metavar="KEY=VALUE",
                   help="an FMTPolicy option for every teacher, e.g. storm_margin_nm=6")  # fmt: skip
    r = sub.add_parser("record", help="record demonstrations on training scenarios")
    r.add_argument("--mode", default="mix")
    r.add_argument("--filter", default="maf")
    r.add_argument("--preset", default="paper-n8")
    r.add_argument("--seed", type=int, required=True)
    r.add_argument("--episodes", type=int, default=1000)
    r.add_argument("--num-envs", type=int, default=50)
    r.add_argument("--residual-deg", type=float, default=180.0)
    r.add_argument("--out", required=True)
    b = sub.add_parser("bc", help="clone demonstrations into the rule-residual actor")
    b.add_argument("--demos", required=True, help="comma-separated files of `record`")
    b.add_argument("--mode", default="hindsight", help="the teacher of the DAgger rounds")
    b.add_argument("--preset", default="paper-n8")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--epochs", type=int, default=20)
    b.add_argument("--batch-size", type=int, default=1024)
    b.add_argument("--lr", type=float, default=1e-3)
    b.add_argument("--residual-deg", type=float, default=180.0)
    b.add_argument("--dagger", type=int, default=0, help="DAgger rounds after the first fit")
    b.add_argument("--dagger-episodes", type=int, default=500)
    b.add_argument("--dagger-seed", type=int, default=100, help="round r flies seed this + r")
    b.add_argument("--beta", type=float, default=0.0, help="share of DAgger scenarios the "
                   "teacher flies")  # fmt: skip
    b.add_argument("--num-envs", type=int, default=50)
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--check-runs", type=int, default=0)
    b.add_argument("--out", required=True, help="folder of policy.pt and bc.json")
    c = sub.add_parser("score", help="a cloned actor's intent against held-out demonstrations")
    c.add_argument("--policy", required=True)
    c.add_argument("--demos", required=True, help="comma-separated files of `record`")
    c.add_argument("--out", default=None, help="write the figures to this JSON file")
    args = p.parse_args(argv)
    return {"teachers": _teachers, "record": _record, "bc": _bc, "score": _score}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
