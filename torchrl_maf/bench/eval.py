"""``torchrl-maf bench eval``: how long the evaluation protocol takes per method.

Times ``evaluate`` on ``--runs`` scenarios of ``--preset`` (default 100 runs of paper-n8) for
a small shared MLP policy (untrained: speed does not depend on the weights), the straight
line, MVP and FMT*, and prints the median wall time over ``--repeats`` with the decision time
per aircraft and step. Quote medians: this is a shared machine.

Example::

    torchrl-maf bench eval --runs 100 --preset paper-n8 --repeats 3
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import MultiAgentMLP

from torchrl_maf._text import ArgumentParser, plain
from torchrl_maf.evaluation.methods import resolve_method
from torchrl_maf.evaluation.protocol import evaluate

__all__ = ["main", "small_mlp_policy"]


def small_mlp_policy(env, *, num_cells: int = 64, depth: int = 2):
    """A shared-parameter MultiAgentMLP actor on the local observation, tanh-squashed."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        MultiAgentMLP(
            n_agent_inputs=env.obs_dim,
            n_agent_outputs=1,
            n_agents=env.n_agents,
            centralized=False,
            share_params=True,
            depth=depth,
            num_cells=num_cells,
            activation_class=torch.nn.Tanh,
        ),
        torch.nn.Tanh(),
    )
    return TensorDictModule(
        net, in_keys=[("agents", "observation")], out_keys=[("agents", "action")]
    )


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="torchrl-maf bench eval", description=plain(__doc__, first_line=True))
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--preset", default="paper-n8")
    p.add_argument(
        "--methods",
        default="mlp,straight,mvp,fmt",
        help="comma-separated: mlp and any evaluate method name",
    )
    p.add_argument("--repeats", type=int, default=3, help="repeats per method")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    try:
        factories = {m: (small_mlp_policy if m == "mlp" else resolve_method(m)) for m in methods}
        for key in ("runs", "repeats", "threads"):
            if getattr(args, key) < 1:
                raise ValueError(f"--{key}={getattr(args, key)} is invalid: expected >= 1")
    except ValueError as err:
        print(f"torchrl-maf bench eval: {err}", file=sys.stderr)
        return 2
    rows = []
    print(
        f"evaluate(): {args.runs} runs of {args.preset}, torch threads {args.threads}, "
        f"{platform.machine()} / {platform.python_version()}"
    )
    print(
        f"{'method':<10} {'wall s (median)':>16} {'steps':>6} {'decision ms/aircraft':>22} "
        f"{'p95':>8}  repeats"
    )
    for m in methods:
        # FMT* used to run once (a minute per 100 runs); compiled, it repeats like the rest
        reps = args.repeats
        res = [
            evaluate(
                factories[m], preset=args.preset, n_runs=args.runs, seed=0, method=m, record_runs=()
            )
            for _ in range(reps)
        ]
        wall = statistics.median(r.timing["wall_s"] for r in res)
        dec = statistics.median(r.timing["decision_ms_mean"] for r in res)
        p95 = statistics.median(r.timing["decision_ms_p95"] for r in res)
        row = {
            "method": m,
            "wall_s_median": wall,
            "walls_s": [r.timing["wall_s"] for r in res],
            "steps": res[0].steps,
            "decision_ms_mean": dec,
            "decision_ms_p95": p95,
            "goal_reach": res[0].rate("reached"),
        }
        if "policy" in res[0].timing:
            row["policy"] = res[0].timing["policy"]
        rows.append(row)
        print(
            f"{m:<10} {wall:>16.2f} {res[0].steps:>6} {dec:>22.4f} {p95:>8.4f}  {reps}", flush=True
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps(
                {
                    "runs": args.runs,
                    "preset": args.preset,
                    "threads": args.threads,
                    "machine": platform.machine(),
                    "rows": rows,
                },
                indent=1,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
