"""Pre-train MAF-Net (``torchrl-maf pretrain-filter``): simulator states, random raw actions
labelled by the mask, the paper's head losses; writes a checkpoint for ``MAFNet.from_pretrained``.

    torchrl-maf pretrain-filter                                  # the default config, ~5 min
    torchrl-maf pretrain-filter train.steps=300 data.n_states=20000   # a quick one
    torchrl-maf pretrain-filter checkpoint=torchrl_maf/assets/mafnet_default.pt  # the shipped one

Everything with logic lives in :mod:`torchrl_maf.filters` (data, pretrain, mafnet); this
file only wires.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from storm_airspace import AirspaceConfig
from torchrl_maf_recipes._hydra import run_hydra

from torchrl_maf.filters import MAFNet, save_checkpoint
from torchrl_maf.filters.data import DEFAULT_SETTINGS, StateSetting, sample_states
from torchrl_maf.filters.pretrain import pretrain
from torchrl_maf.training.checkpoint import new_run_dir
from torchrl_maf.training.logging import RunLogger, check_logger_backend

CONF = str(Path(__file__).resolve().parent / "conf")


def _settings(raw) -> tuple[StateSetting, ...]:
    if raw is None:
        return DEFAULT_SETTINGS
    out = []
    for i, s in enumerate(raw):
        if not isinstance(s, dict) or "mode" not in s:
            raise ValueError(
                f"data.settings[{i}]={s!r} is invalid: expected a mapping with "
                "'mode' and optional 'overrides', 'weight'"
            )
        out.append(
            StateSetting(s["mode"], dict(s.get("overrides") or {}), float(s.get("weight", 1.0)))
        )
    return tuple(out)


def check_config(cfg: DictConfig) -> None:
    """Fail before any work on a value that would break pre-training later."""
    check_logger_backend(cfg.logger.backend)  # unknown, or its module not installed
    for key in ("steps", "batch_size", "eval_every"):
        v = cfg.train[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"train.{key}={v!r} is invalid: expected an integer >= 1")
    for key in ("n_states", "heldout_states", "num_envs", "every"):
        v = cfg.data[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"data.{key}={v!r} is invalid: expected an integer >= 1")
    if not (0.0 <= cfg.train.boundary_fraction <= 1.0):
        raise ValueError(
            f"train.boundary_fraction={cfg.train.boundary_fraction!r} is invalid: "
            "expected a fraction in [0, 1]"
        )
    _settings(
        OmegaConf.to_container(cfg.data.settings, resolve=True)
        if cfg.data.settings is not None
        else None
    )
    AirspaceConfig().replace(**dict(OmegaConf.to_container(cfg.env, resolve=True) or {}))


def run(cfg: DictConfig, run_dir: str | Path | None = None) -> dict:
    """Pre-train with the composed config; returns the held-out figures and the paths."""
    check_config(cfg)
    torch.set_num_threads(int(cfg.torch_threads))
    torch.manual_seed(int(cfg.seed))
    t0 = time.time()
    if run_dir is None:
        run_dir = cfg.run_dir or new_run_dir(Path("runs") / "pretrain_filter")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    env_cfg = AirspaceConfig().replace(**dict(OmegaConf.to_container(cfg.env, resolve=True) or {}))
    settings = _settings(
        OmegaConf.to_container(cfg.data.settings, resolve=True)
        if cfg.data.settings is not None
        else None
    )
    d = cfg.data
    train_states = sample_states(
        int(d.n_states),
        config=env_cfg,
        settings=settings,
        seed=int(cfg.seed),
        num_envs=int(d.num_envs),
        every=int(d.every),
    )
    heldout = sample_states(
        int(d.heldout_states),
        config=env_cfg,
        settings=settings,
        seed=int(cfg.seed) + 10_000,
        num_envs=int(d.num_envs),
        every=int(d.every),
    )
    t_data = time.time() - t0
    net = MAFNet(config=env_cfg, **OmegaConf.to_container(cfg.model, resolve=True))
    logger = RunLogger(
        run_dir,
        backend=cfg.logger.backend,
        exp_name=cfg.logger.exp_name,
        project=cfg.logger.project,
        wandb_mode=cfg.logger.wandb_mode,
    )
    t = cfg.train
    res = pretrain(
        net,
        train_states,
        steps=int(t.steps),
        batch_size=int(t.batch_size),
        lr=float(t.lr),
        lr_end_factor=float(t.lr_end_factor),
        boundary_fraction=float(t.boundary_fraction),
        choice_weight=float(t.choice_weight),
        seed=int(cfg.seed),
        eval_states=heldout,
        eval_every=int(t.eval_every),
        log=lambda row, step: logger.log({"step": step, **row}, step),
        progress=bool(cfg.progress_bar),
    )
    heldout_figs = {k[len("eval/") :]: v for k, v in res.items() if k.startswith("eval/")}
    info = {
        "heldout": heldout_figs,
        "train": {
            "steps": int(t.steps),
            "n_states": int(d.n_states),
            "seed": int(cfg.seed),
            "data_s": round(t_data, 1),
            "total_s": round(time.time() - t0, 1),
        },
        "recipe": OmegaConf.to_container(cfg, resolve=True),
    }
    ck_path = Path(cfg.checkpoint) if cfg.checkpoint else run_dir / "mafnet.pt"
    save_checkpoint(net, ck_path, extra=info)
    (run_dir / "pretrain_summary.json").write_text(json.dumps(info, indent=2, default=str))
    print(
        f"MAF-Net written to {ck_path} ({info['train']['total_s']} s); held-out: left unsafe "
        f"{heldout_figs['left_unsafe']:.4f}, desired change "
        f"{heldout_figs['desired_mean_abs_change']:.4f}"
    )
    return {"checkpoint": str(ck_path), "run_dir": str(run_dir), **info}


@hydra.main(config_path=CONF, config_name="pretrain_filter", version_base=None)
def hydra_main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except ValueError as err:  # a bad config value: one clear line, not a traceback
        print(f"torchrl-maf pretrain-filter: {err}", file=sys.stderr)
        sys.exit(2)


def main(argv: list[str] | None = None) -> int:
    """``torchrl-maf pretrain-filter [overrides]``: hydra overrides as arguments."""
    return run_hydra(
        hydra_main,
        "torchrl-maf pretrain-filter",
        argv,
        config_dir=CONF,
        config_name="pretrain_filter",
        open_keys=("env",),  # AirspaceConfig fields, validated when the config is built
        check=check_config,
    )


if __name__ == "__main__":
    sys.exit(main())
