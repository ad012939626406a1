"""MAF-Net: the multi-head action filter of the paper (Sec. 4.3, Eq. 20 to 26), as a module.

The network (docs/filters.md has the full design and the reasons):

* Features, all differentiable in the raw action ``a`` (clipped to ``[-1, 1]``): the window
  of the K mask bins that ``a`` can reach (:func:`~torchrl_maf.filters.geometry.bin_window`)
  with, per slot, its mask class (unsafe / undesired / desired), whether it is reachable, and
  the offset from ``a`` to the slot's aim point (the nearest action ``margin`` inside it);
  plus ``a``, the heading's phase inside its bin, and the gate below.
* Gate (no parameters): the soft membership of the candidate heading in the window bins,
  ``s_j = sigmoid((a - lo_j) / tau) - sigmoid((a - hi_j) / tau)``, dotted with the mask
  classes, gives ``g_unsafe + g_undesired + g_desired = 1``.
* A shared trunk (MLP) and three heads. Head 1 (projection) and Head 3 (pull toward the
  desired set) score K + 1 choices, "keep ``a``" and the K aim points, and output the
  softmax-weighted choice; Head 3 then blends it with ``a`` as ``(a + zeta c) / (1 + zeta)``,
  the minimiser of ``||y - a||^2 + zeta ||y - a_desired||^2`` (Eq. 23 plus Eq. 25). Head 2 is
  the identity plus a small learned residual (Eq. 23).
* Output (variant ``"full"``): ``g_unsafe h1 + g_desired h2 + g_undesired h3``. The ablation
  variants route one class to their head and pass the others unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from storm_airspace import AirspaceConfig
from torch import nn

from torchrl_maf._io import write_atomic
from torchrl_maf._version import __version__

from .base import ActionFilter, FilterCore
from .geometry import BinWindow, bin_window, window_size

__all__ = [
    "MAFNet",
    "VARIANTS",
    "DEFAULT_CHECKPOINT",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "save_checkpoint",
    "load_checkpoint",
]

VARIANTS = ("full", "h1", "h2", "h3")
FORMAT_NAME = "torchrl_maf.mafnet"
#: bump when the checkpoint layout or the feature definition changes
FORMAT_VERSION = 1
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "assets" / "mafnet_default.pt"


def _check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise ValueError(f"variant={variant!r} is invalid: expected one of {list(VARIANTS)}")
    return variant


def _softmax(x: torch.Tensor) -> torch.Tensor:
    # torch.softmax over a last dimension of 4 is ~100x slower on CPU than these three ops
    e = torch.exp(x - x.amax(-1, keepdim=True))
    return e / e.sum(-1, keepdim=True)


class _MAFNetCore(FilterCore):
    def __init__(
        self,
        *,
        config: AirspaceConfig,
        variant: str,
        hidden: int,
        depth: int,
        margin_deg: float,
        gate_temperature: float,
        zeta: float,
        residual_scale: float,
    ) -> None:
        super().__init__(config=config)
        half = 0.5 * config.bin_width_deg
        if not (0.0 < margin_deg < half):
            raise ValueError(
                f"margin_deg={margin_deg!r} is invalid: expected 0 < margin_deg < {half}"
            )
        if not (isinstance(hidden, int) and hidden > 0):
            raise ValueError(f"hidden={hidden!r} is invalid: expected a positive integer")
        if not (isinstance(depth, int) and depth >= 1):
            raise ValueError(f"depth={depth!r} is invalid: expected an integer >= 1")
        if not gate_temperature > 0:
            raise ValueError(f"gate_temperature={gate_temperature!r} is invalid: expected > 0")
        if not zeta > 0:
            raise ValueError(f"zeta={zeta!r} is invalid: expected > 0")
        self.variant = _check_variant(variant)
        self.margin = float(margin_deg) / self.max_turn_deg
        self.tau = float(gate_temperature)
        self.zeta = float(zeta)
        self.residual_scale = float(residual_scale)
        self.K = window_size(self.n_bins, self.max_turn_deg)
        n_in = 5 + 6 * self.K
        layers: list[nn.Module] = []
        for i in range(depth):
            layers += [nn.Linear(n_in if i == 0 else hidden, hidden), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        self.head1 = nn.Linear(hidden, self.K + 1)
        self.head2 = nn.Linear(hidden, 1)
        self.head3 = nn.Linear(hidden, self.K + 1)
        # Head 2 starts as the exact identity; pre-training keeps its residual near zero
        nn.init.zeros_(self.head2.weight)
        nn.init.zeros_(self.head2.bias)

    # ------------------------------------------------------------------ pieces
    def gate(self, a: torch.Tensor, w: BinWindow) -> torch.Tensor:
        """``[..., 3]`` soft class (unsafe, undesired, desired) of the candidate heading."""
        s = torch.sigmoid((a - w.lo) / self.tau) - torch.sigmoid((a - w.hi) / self.tau)
        s = s / s.sum(-1, keepdim=True).clamp(min=1e-6)
        cls = torch.stack([w.unsafe, w.undesired, w.desired], -1)  # [..., K, 3]
        return (s.unsqueeze(-1) * cls).sum(-2)

    def heads(
        self, action: torch.Tensor, mask: torch.Tensor, observation: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Every intermediate of the forward pass (used by pre-training and the tests)."""
        a = action.clamp(-1.0, 1.0)
        w = bin_window(self.heading(observation).to(a.dtype), mask.to(a.dtype), self.max_turn_deg)
        anchors = w.anchors(a, self.margin)
        r = w.reach.to(a.dtype)
        diff = (anchors - a) * r
        g = self.gate(a, w)
        x = torch.cat(
            [
                a,
                2.0 * w.phase.unsqueeze(-1) - 1.0,
                g,
                w.unsafe * r,
                w.undesired * r,
                w.desired * r,
                r,
                diff,
                diff.abs(),
            ],
            -1,
        )
        z = self.trunk(x.to(self.head1.weight.dtype))
        choices = torch.cat([a, anchors], -1)  # [..., K + 1]: keep, or aim at slot j
        l1, l3 = self.head1(z), self.head3(z)
        h1 = (_softmax(l1) * choices).sum(-1, keepdim=True)
        h2 = a + self.residual_scale * torch.tanh(self.head2(z))
        c3 = (_softmax(l3) * choices).sum(-1, keepdim=True)
        h3 = (a + self.zeta * c3) / (1.0 + self.zeta)
        g_u, g_n, g_d = g[..., 0:1], g[..., 1:2], g[..., 2:3]
        out = self.route(a, h1, h2, h3, g_u, g_n, g_d, self.variant)
        return dict(
            a=a,
            h1=h1,
            h2=h2,
            h3=h3,
            c3=c3,
            l1=l1,
            l3=l3,
            g_u=g_u,
            g_n=g_n,
            g_d=g_d,
            out=out,
            window=w,
        )

    @staticmethod
    def route(a, h1, h2, h3, g_u, g_n, g_d, variant: str) -> torch.Tensor:
        if variant == "full":
            out = g_u * h1 + g_n * h3 + g_d * h2
        elif variant == "h1":  # unsafe -> Head 1, the others unchanged
            out = g_u * h1 + (1.0 - g_u) * a
        elif variant == "h2":  # desired -> Head 2 (learned identity), the others unchanged
            out = g_d * h2 + (1.0 - g_d) * a
        else:  # "h3": undesired -> Head 3, the others (unsafe included) unchanged
            out = g_n * h3 + (1.0 - g_n) * a
        return out.clamp(-1.0, 1.0)

    def filter(self, action, mask, observation):
        return self.heads(action, mask, observation)["out"].to(action.dtype)


class MAFNet(ActionFilter):
    """MAF-Net, the differentiable multi-head action filter (paper Sec. 4.3).

    Use :meth:`from_pretrained` for the shipped, pre-trained and frozen network; construct
    directly only to pre-train one (``torchrl-maf pretrain-filter``). Gradients flow from the
    filtered action to the raw one (no ``no_grad``, no ``detach`` on the action path), also
    when the parameters are frozen.

    Args:
        config: the airspace config (mask layout: n_probes, max_turn_deg); default
            ``AirspaceConfig()``.
        variant: ``"full"`` (three heads) or ``"h1"`` / ``"h2"`` / ``"h3"`` (one head, the
            paper's ablation): which classes are routed to a head; the rest pass unchanged.
        hidden, depth: trunk width and number of hidden layers.
        margin_deg: how far inside a safe bin the aim points lie (deg of heading).
        gate_temperature: width of the soft bin membership (action units).
        zeta: Head 3's penalty coefficient (paper: 1).
        residual_scale: bound of Head 2's learned residual (action units).
        escape: when no reachable bin is safe, turn fully towards the nearest safe bin (the
            network only sees the reachable bins; docs/filters.md). Not part of the network.
        in_keys, out_keys: see :class:`~torchrl_maf.filters.ActionFilter`.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, seed=0)
        >>> maf = MAFNet.from_pretrained()
        >>> td = env.reset()
        >>> td["agents", "action"] = torch.zeros(2, 8, 1, requires_grad=True)
        >>> out = maf(td)["agents", "action"]
        >>> out.requires_grad, maf.differentiable
        (True, True)
    """

    differentiable = True

    def __init__(
        self,
        *,
        config: AirspaceConfig | None = None,
        variant: str = "full",
        hidden: int = 64,
        depth: int = 2,
        margin_deg: float = 3.0,
        gate_temperature: float = 0.005,
        zeta: float = 1.0,
        residual_scale: float = 0.1,
        escape: bool = True,
        in_keys=None,
        out_keys=None,
    ) -> None:
        config = config or AirspaceConfig()
        self._arch = dict(
            hidden=hidden,
            depth=depth,
            margin_deg=margin_deg,
            gate_temperature=gate_temperature,
            zeta=zeta,
            residual_scale=residual_scale,
        )
        core = _MAFNetCore(config=config, variant=variant, **self._arch)
        super().__init__(core, in_keys=in_keys, out_keys=out_keys, escape=escape)
        self.airspace_config = config

    @property
    def variant(self) -> str:
        return self.module.variant

    @variant.setter
    def variant(self, value: str) -> None:
        self.module.variant = _check_variant(value)

    @property
    def arch(self) -> dict:
        """Constructor arguments that fix the network (saved in checkpoints)."""
        return dict(self._arch)

    def freeze(self) -> MAFNet:
        """Parameters stop learning (``requires_grad=False``), eval mode; gradients still
        reach the raw action."""
        self.requires_grad_(False)
        return self.eval()

    def heads(self, action, mask, observation) -> dict[str, torch.Tensor]:
        """All heads, gates and the output for tensors (not tensordicts)."""
        self.module.check(action, mask, observation)
        return self.module.heads(action, mask, observation)

    # ------------------------------------------------------------------ checkpoints
    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike | None = None,
        *,
        variant: str | None = None,
        config: AirspaceConfig | None = None,
        device: str | torch.device | None = None,
        escape: bool = True,
        in_keys=None,
        out_keys=None,
    ) -> MAFNet:
        """Load a pre-trained MAF-Net, frozen.

        Args:
            path: a checkpoint of ``torchrl-maf pretrain-filter``; default the one shipped in
                ``torchrl_maf/assets/mafnet_default.pt`` (trained for ``AirspaceConfig()``).
            variant: routing variant (default ``"full"``).
            config: the airspace config it will filter for; its mask layout (n_probes,
                max_turn_deg) must be the checkpoint's. Default: the checkpoint's config.
            device: where to put the parameters.
            escape: see :class:`MAFNet`.
            in_keys, out_keys: see :class:`~torchrl_maf.filters.ActionFilter`.

        Raises:
            ValueError: the file is not a MAF-Net checkpoint, has another format version, or
                was trained for another mask layout.
        """
        ck = load_checkpoint(path)
        layout = ck["mask_layout"]
        trained_cfg = AirspaceConfig.from_dict(ck["config"])
        if config is None:
            config = trained_cfg
        mine = {"n_bins": int(config.n_probes), "max_turn_deg": float(config.max_turn_deg)}
        theirs = {"n_bins": int(layout["n_bins"]), "max_turn_deg": float(layout["max_turn_deg"])}
        if mine != theirs:
            raise ValueError(
                f"checkpoint {ck['_path']} was trained for mask layout {theirs}, but the config "
                f"asks for {mine}; pre-train one for it with `torchrl-maf pretrain-filter "
                f"+env.n_probes={mine['n_bins']} +env.max_turn_deg={mine['max_turn_deg']}`"
            )
        net = cls(
            config=config,
            variant=variant or "full",
            escape=escape,
            in_keys=in_keys,
            out_keys=out_keys,
            **ck["arch"],
        )
        net.module.load_state_dict(ck["state_dict"])
        if device is not None:
            net = net.to(device)
        net.checkpoint_info = {k: v for k, v in ck.items() if k not in ("state_dict",)}
        return net.freeze()


def save_checkpoint(
    net: MAFNet, path: str | os.PathLike, *, extra: Mapping[str, Any] | None = None
) -> Path:
    """Write ``net`` atomically (:func:`torchrl_maf._io.write_atomic`) with its config, mask
    layout, architecture and format version."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = net.airspace_config
    ck = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "mask_layout": {"n_bins": int(cfg.n_probes), "max_turn_deg": float(cfg.max_turn_deg)},
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.to_dict().items()},
        "arch": net.arch,
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.module.state_dict().items()},
        "extra": dict(extra or {}),
    }
    return write_atomic(path, lambda f: torch.save(ck, f))


def load_checkpoint(path: str | os.PathLike | None = None) -> dict:
    """Read and validate a MAF-Net checkpoint (default: the shipped one)."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(
            f"no MAF-Net checkpoint at {path}; train one with `torchrl-maf pretrain-filter`"
        )
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file gets the same clear error
        raise ValueError(f"{path} is not a readable MAF-Net checkpoint: {err}") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT_NAME:
        raise ValueError(
            f"{path} is not a MAF-Net checkpoint (expected format {FORMAT_NAME!r}, got "
            f"{ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})"
        )
    if ck.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} has MAF-Net checkpoint format version {ck.get('format_version')!r} "
            f"(written by torchrl-maf {ck.get('package_version')!r}); this torchrl-maf reads "
            f"version {FORMAT_VERSION}: re-run `torchrl-maf pretrain-filter`"
        )
    for key in ("mask_layout", "config", "arch", "state_dict"):
        if key not in ck:
            raise ValueError(f"{path} is a damaged MAF-Net checkpoint: no {key!r} entry")
    ck["_path"] = str(path)
    return ck
