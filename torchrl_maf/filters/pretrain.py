"""Pre-training of MAF-Net on random raw actions labelled by the mask (paper Sec. 4.3.2).

The losses, per mini-batch of (state, uniform random raw action):

* Head 1, paper Eq. 22: ``1 - exp(-|h1 - a_safe|)`` with ``a_safe`` the projection target
  (:func:`~torchrl_maf.filters.geometry.filter_targets`); averaged over unsafe candidates
  and, separately, over safe ones (whose target is the action itself, so that Head 1 is
  harmless where the gate mixes it in at a bin edge).
* Head 2, paper Eq. 23: ``|h2 - a|^2`` (the identity), every action.
* Head 3, paper Eq. 23 + Eq. 25 with ``zeta``: ``|h3 - a|^2 + zeta |h3 - a_desired|^2``,
  every action (``a_desired`` is the action itself for desired candidates and the projection
  target for unsafe ones).
* Output (the gating loss of this design): ``1 - exp(-|y - y*|)`` on the routed output of
  the full variant, so the heads agree where the soft gate mixes them.
* Choice: cross-entropy of Head 1's and Head 3's choice logits against the labelled choice
  (keep, or aim at window slot j), weight ``choice_weight``; it sharpens the softmax choice,
  which the regression losses alone do slowly.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
import torch.nn.functional as F

from .data import as_tensordict, evaluate_filter, iter_batches, sample_actions
from .geometry import OBSERVATION_KEY, filter_targets
from .mafnet import MAFNet

__all__ = ["mafnet_losses", "pretrain"]


def _mean(x: torch.Tensor, sel: torch.Tensor) -> torch.Tensor:
    sel = sel.to(x.dtype)
    return (x * sel).sum() / sel.sum().clamp(min=1.0)


def mafnet_losses(
    net: MAFNet,
    heading: torch.Tensor,
    mask: torch.Tensor,
    action: torch.Tensor,
    *,
    choice_weight: float = 0.1,
) -> dict[str, torch.Tensor]:
    """The pre-training losses of one batch (see the module docstring); ``"loss"`` is the sum."""
    cfg = net.airspace_config
    obs = as_tensordict(heading, mask, action, cfg).get(OBSERVATION_KEY)
    hs = net.heads(action, mask, obs)
    a = hs["a"]
    core = net.module
    tg = filter_targets(a.detach(), hs["window"], margin=core.margin)
    unsafe = tg.cls == 0
    zeta = core.zeta
    l1 = 1.0 - torch.exp(-(hs["h1"] - tg.safe).abs())
    loss1 = _mean(l1, unsafe) + _mean(l1, ~unsafe)
    loss2 = ((hs["h2"] - a) ** 2).mean()
    loss3 = ((hs["h3"] - a) ** 2 + zeta * (hs["h3"] - tg.desired) ** 2).mean()
    target = torch.where(
        unsafe,
        tg.safe,
        torch.where(tg.cls == 2, a.detach(), (a.detach() + zeta * tg.desired) / (1.0 + zeta)),
    )
    full = core.route(a, hs["h1"], hs["h2"], hs["h3"], hs["g_u"], hs["g_n"], hs["g_d"], "full")
    loss_out = (1.0 - torch.exp(-(full - target).abs())).mean()
    loss_choice = F.cross_entropy(
        hs["l1"].reshape(-1, hs["l1"].shape[-1]), tg.safe_choice.reshape(-1)
    ) + F.cross_entropy(hs["l3"].reshape(-1, hs["l3"].shape[-1]), tg.desired_choice.reshape(-1))
    loss = loss1 + loss2 + loss3 + loss_out + choice_weight * loss_choice
    return dict(
        loss=loss, head1=loss1, head2=loss2, head3=loss3, output=loss_out, choice=loss_choice
    )


def pretrain(
    net: MAFNet,
    states: Mapping[str, torch.Tensor],
    *,
    steps: int = 3000,
    batch_size: int = 4096,
    lr: float = 3e-3,
    lr_end_factor: float = 0.05,
    boundary_fraction: float = 0.2,
    choice_weight: float = 0.1,
    seed: int = 0,
    eval_states: Mapping[str, torch.Tensor] | None = None,
    eval_every: int = 500,
    log: Callable[[dict, int], None] | None = None,
    progress: bool = True,
) -> dict[str, float]:
    """Train ``net`` in place; returns the last held-out figures (or last losses).

    Args:
        net: an untrained (or partly trained) MAFNet.
        states: ``{"heading", "mask"}`` from :func:`~torchrl_maf.filters.data.sample_states`.
        steps, batch_size, lr: Adam steps, states per step, initial learning rate (cosine
            decay to ``lr * lr_end_factor``).
        boundary_fraction: share of raw actions drawn near a bin edge.
        choice_weight: weight of the choice cross-entropy.
        seed: seed of batches and actions.
        eval_states: held-out states measured every ``eval_every`` steps and at the end.
        log: called as ``log(metrics, step)``.
        progress: show a tqdm bar.
    """
    from tqdm.auto import tqdm

    for name, v in (("steps", steps), ("batch_size", batch_size)):
        if not (isinstance(v, int) and v > 0):
            raise ValueError(f"{name}={v!r} is invalid: expected a positive integer")
    net.train().requires_grad_(True)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=lr * lr_end_factor)
    batches = iter_batches(states, batch_size, gen)
    T = net.airspace_config.max_turn_deg
    last: dict[str, float] = {}
    bar = tqdm(range(1, steps + 1), desc="pretrain MAF-Net", disable=not progress)
    for step in bar:
        h, m = next(batches)
        a = sample_actions(h, m, max_turn_deg=T, boundary_fraction=boundary_fraction, generator=gen)
        losses = mafnet_losses(net, h, m, a, choice_weight=choice_weight)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        sched.step()
        last = {f"train/{k}": float(v.detach()) for k, v in losses.items()}
        if step % 50 == 0:
            bar.set_postfix(loss=f"{last['train/loss']:.4f}")
            if log is not None:
                log({**last, "train/lr": sched.get_last_lr()[0]}, step)
        if eval_states is not None and (step % eval_every == 0 or step == steps):
            net.eval()
            ev = evaluate_filter(net, eval_states, config=net.airspace_config, seed=seed + 1)
            net.train()
            last.update({f"eval/{k}": float(v) for k, v in ev.items()})
            if log is not None:
                log({f"eval/{k}": float(v) for k, v in ev.items()}, step)
            bar.write(
                f"step {step}: left unsafe {ev['left_unsafe']:.4f}, desired change "
                f"{ev['desired_mean_abs_change']:.4f}, grad(desired) {ev['grad_desired_mean']:.3f}"
            )
    net.eval()
    return last
