"""Action filters: the contract, the registry, candidate bins, routing, gradients, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from storm_airspace import AirspaceConfig, AirspaceSim, obs_layout
from tensordict import TensorDict

from torchrl_maf.filters import (
    DEFAULT_CHECKPOINT,
    FILTERS,
    IdentityFilter,
    MAFNet,
    ProjectionFilter,
    candidate_bin,
    make_filter,
    register_filter,
    save_checkpoint,
)
from torchrl_maf.filters.data import as_tensordict, evaluate_filter, sample_states
from torchrl_maf.filters.mafnet import FORMAT_VERSION

ACTION, RAW, MASK, OBS = (
    ("agents", "action"),
    ("agents", "action_raw"),
    ("agents", "action_mask"),
    ("agents", "observation"),
)

pytestmark = pytest.mark.numerics
CFG = AirspaceConfig()
OBS_DIM = obs_layout(CFG)["active"].stop


@pytest.fixture(scope="module")
def maf():
    return MAFNet.from_pretrained()


@pytest.fixture(scope="module")
def heldout():
    # states the shipped checkpoint never saw (pre-training uses seeds 0 and 10000)
    return sample_states(4000, seed=123, num_envs=16)


def _td(batch, *, seed=0):
    g = torch.Generator().manual_seed(seed)
    h = torch.rand(*batch, generator=g) * 2 * math.pi
    obs = torch.randn(*batch, OBS_DIM, generator=g)
    obs[..., 2], obs[..., 3] = torch.sin(h), torch.cos(h)
    mask = torch.tensor([0.0, 0.5, 1.0])[torch.randint(0, 3, (*batch, 12), generator=g)]
    act = torch.rand(*batch, 1, generator=g) * 2 - 1
    return TensorDict({OBS: obs, MASK: mask, ACTION: act}, batch_size=batch[:-1])


def _hand(heading_deg, mask_bins: dict, actions):
    """States at one heading, a mask with the given bins (others unsafe), several actions."""
    n = len(actions)
    h = torch.deg2rad(torch.full((n,), float(heading_deg)))
    mask = torch.zeros(n, 12)
    for k, v in mask_bins.items():
        mask[:, k] = v
    return as_tensordict(
        torch.stack([torch.sin(h), torch.cos(h)], -1),
        mask,
        torch.tensor(actions, dtype=torch.float32)[:, None],
        CFG,
    )


# ---------------------------------------------------------------------------- contract
@pytest.mark.parametrize("name", ["identity", "projection", "maf"])
@pytest.mark.parametrize("batch", [(8,), (4, 8), (3, 4, 8)])
def test_contract_keys_shapes_and_raw_action(name, batch, maf):
    f = maf if name == "maf" else make_filter(name)
    td = _td(batch)
    raw = td.get(ACTION).clone()
    out = f(td)
    assert out.get(ACTION).shape == (*batch, 1)
    assert out.get(RAW).shape == (*batch, 1)
    assert torch.equal(out.get(RAW), raw)
    a = out.get(ACTION)
    assert torch.isfinite(a).all() and (a.abs() <= 1).all()
    assert isinstance(f.differentiable, bool)
    assert list(f.in_keys) == [ACTION, MASK, OBS] and list(f.out_keys) == [RAW, ACTION]


def test_keys_can_be_overridden(maf):
    f = ProjectionFilter(in_keys=["a", "m", "o"], out_keys=["a_raw", "a_safe"])
    td = _td((5,)).rename_key_(ACTION, "a").rename_key_(MASK, "m").rename_key_(OBS, "o")
    out = f(td)
    assert torch.equal(out["a_raw"], out["a"]) and out["a_safe"].shape == (5, 1)
    with pytest.raises(ValueError, match="in_keys"):
        IdentityFilter(in_keys=["a"])
    g = MAFNet.from_pretrained().set_keys(
        action="a", action_mask="m", observation="o", action_raw="r"
    )
    out = g(td.clone())
    assert torch.equal(out["r"], td["a"]) and out["a"].shape == (5, 1)


def test_identity_is_identity():
    td = _td((4, 8))
    a = td.get(ACTION).clone()
    assert torch.equal(IdentityFilter()(td).get(ACTION), a)


# ---------------------------------------------------------------------------- registry
def test_registry_names_and_unknown_name():
    assert sorted(FILTERS) == ["identity", "maf", "maf_h1", "maf_h2", "maf_h3", "projection"]
    assert make_filter("maf_h2").variant == "h2" and make_filter("maf").variant == "full"
    assert make_filter("projection").differentiable is False
    assert make_filter("maf").differentiable is True
    with pytest.raises(ValueError, match="unknown filter 'nope'.*identity.*projection"):
        make_filter("nope")


def test_register_filter():
    register_filter(
        "test_proj_wide", lambda *, config: ProjectionFilter(config=config, margin_deg=6.0)
    )
    try:
        assert isinstance(make_filter("test_proj_wide"), ProjectionFilter)
        with pytest.raises(ValueError, match="already registered"):
            register_filter("test_proj_wide", IdentityFilter)
    finally:
        FILTERS.pop("test_proj_wide")


# ---------------------------------------------------------------------------- candidate_bin
def test_candidate_bin_agrees_with_simulator():
    for seed, turn in ((0, 30.0), (1, 15.0), (2, 45.0)):
        cfg = AirspaceConfig(max_turn_deg=turn, n_aircraft=8)
        sim = AirspaceSim(cfg, num_envs=16, seed=seed)
        sim.reset()
        rng = np.random.default_rng(seed)
        for step in range(6):
            sim.step(rng.uniform(-1, 1, (16, 8)))
            if step % 2:
                sim.hdg = rng.uniform(0, 2 * np.pi, sim.hdg.shape)
            o = sim.observe()
            a = rng.uniform(-1.3, 1.3, (16, 8))
            a[0, :4] = [-1.0, 1.0, 0.0, 0.5]
            td = TensorDict(
                {OBS: torch.from_numpy(o["observation"]), MASK: torch.from_numpy(o["action_mask"])},
                batch_size=[16],
            )
            got = candidate_bin(td, torch.from_numpy(a).float()[..., None], max_turn_deg=turn)
            want = sim.candidate_bin(torch.from_numpy(a).float().double().numpy())
            assert got.dtype == torch.long and got.shape == (16, 8, 1)
            np.testing.assert_array_equal(got[..., 0].numpy(), want)


def test_candidate_bin_bad_input():
    td = _td((2, 8))
    with pytest.raises(ValueError, match="max_turn_deg"):
        candidate_bin(td, td.get(ACTION), max_turn_deg=0)
    with pytest.raises(ValueError, match="action has shape"):
        candidate_bin(td, torch.zeros(2, 8))


# ---------------------------------------------------------------------------- routing
# heading 45 deg: bin 1 in the middle of the window; actions [-1, -0.5) reach bin 0,
# [-0.5, 0.5) bin 1, [0.5, 1] bin 2; aim points lie 0.1 (3 deg) inside a bin.
def _route(f, mask_bins, actions):
    return f(_hand(45.0, mask_bins, actions)).get(ACTION)[:, 0]


@pytest.mark.parametrize("variant", ["full", "h1", "h2", "h3"])
def test_variant_routing_on_hand_made_masks(variant, maf):
    maf.variant = variant
    try:
        # unsafe candidate, desired bin 2 and undesired bin 0 reachable: desired preferred
        out = _route(maf, {0: 0.5, 2: 1.0}, [0.0, 0.3])
        if variant in ("full", "h1"):
            assert ((out > 0.52) & (out < 0.75)).all(), out
        else:
            torch.testing.assert_close(out, torch.tensor([0.0, 0.3]), atol=1e-3, rtol=0)
        # desired candidate: kept by every variant
        out = _route(maf, {1: 1.0}, [-0.3, 0.0, 0.3])
        torch.testing.assert_close(out, torch.tensor([-0.3, 0.0, 0.3]), atol=0.02, rtol=0)
        # undesired candidate, desired bin 2 reachable: Head 3 goes halfway to 0.6
        out = _route(maf, {1: 0.5, 2: 1.0}, [0.0, -0.2])
        if variant in ("full", "h3"):
            torch.testing.assert_close(out, torch.tensor([0.3, 0.2]), atol=0.05, rtol=0)
        else:
            torch.testing.assert_close(out, torch.tensor([0.0, -0.2]), atol=1e-3, rtol=0)
        # nothing safe within reach: the network keeps the action, and the escape turn
        # then sends the aircraft right, towards bin 6 (centre 195 deg, 150 deg away)
        maf.escape = False
        out = _route(maf, {6: 1.0}, [-0.8, 0.2, 0.9])
        torch.testing.assert_close(out, torch.tensor([-0.8, 0.2, 0.9]), atol=0.02, rtol=0)
        maf.escape = True
        out = _route(maf, {6: 1.0}, [-0.8, 0.2, 0.9])
        torch.testing.assert_close(out, torch.ones(3))
        out = _route(maf, {11: 1.0}, [0.8])  # bin 11 (345 deg) is 60 deg to the left
        torch.testing.assert_close(out, -torch.ones(1))
    finally:
        maf.variant = "full"
        maf.escape = True


def test_projection_on_hand_made_masks():
    p = ProjectionFilter()
    # nearest safe side wins among desired bins; desired beats a nearer undesired bin
    out = _route(p, {0: 1.0, 2: 1.0}, [0.2, -0.2])
    torch.testing.assert_close(out, torch.tensor([0.6, -0.6]))
    out = _route(p, {0: 0.5, 2: 1.0}, [-0.4])
    torch.testing.assert_close(out, torch.tensor([0.6]))
    out = _route(p, {0: 0.5}, [0.4])  # only an undesired bin is safe
    torch.testing.assert_close(out, torch.tensor([-0.6]))
    out = _route(p, {6: 1.0}, [0.4, -1.7])  # nothing safe in reach: escape turn right
    torch.testing.assert_close(out, torch.tensor([1.0, 1.0]))
    p.escape = False
    out = _route(p, {6: 1.0}, [0.4, 1.7])  # without it: kept (clipped to [-1, 1])
    torch.testing.assert_close(out, torch.tensor([0.4, 1.0]))
    p.escape = True
    out = _route(p, {1: 0.5}, [0.1])  # safe candidate: kept
    torch.testing.assert_close(out, torch.tensor([0.1]))


def test_projection_never_leaves_unsafe_when_safe_is_reachable(heldout):
    res = evaluate_filter(ProjectionFilter(), heldout, seed=5)
    assert res["unsafe_with_safe"] > 100
    assert res["left_unsafe"] == 0.0
    assert res["desired_mean_abs_change"] == 0.0 and res["undesired_mean_abs_change"] == 0.0
    # and on random hand-made masks with any batch shape
    td = _td((50, 8, 3), seed=3)
    out = ProjectionFilter()(td.clone())
    m = td.get(MASK)
    before = m.gather(-1, candidate_bin(td))
    after = m.gather(-1, candidate_bin(out))
    from torchrl_maf.filters import bin_window, filter_targets
    from torchrl_maf.filters.geometry import heading_deg

    w = bin_window(heading_deg(td.get(OBS)), m, 30.0)
    has_safe = filter_targets(td.get(ACTION), w, margin=0.0).has_safe
    assert ((before == 0) & has_safe).sum() > 100
    assert not ((after == 0) & has_safe).any()
    assert torch.equal(after[before > 0], before[before > 0])


# ---------------------------------------------------------------------------- gradients
def test_gradient_flows_through_frozen_mafnet_into_actor(maf):
    assert not any(p.requires_grad for p in maf.parameters())
    torch.manual_seed(0)
    actor = torch.nn.Sequential(
        torch.nn.Linear(OBS_DIM, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1), torch.nn.Tanh()
    )
    td = _td((6, 8), seed=1)
    td.set(ACTION, actor(td.get(OBS)))
    out = maf(td).get(ACTION)
    assert out.requires_grad
    (out * torch.randn_like(out)).sum().backward()
    grads = [p.grad for p in actor.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 0
    assert all(p.grad is None for p in maf.parameters())


def test_no_gradient_through_projection():
    actor = torch.nn.Linear(OBS_DIM, 1)
    td = _td((6, 8), seed=1)
    td.set(ACTION, torch.tanh(actor(td.get(OBS))))
    out = ProjectionFilter()(td).get(ACTION)
    assert not out.requires_grad
    assert td.get(RAW).requires_grad  # the raw action keeps its graph, the output has none


def test_gradient_finite_nonzero_on_desired_and_undesired(maf):
    td = _hand(45.0, {1: 1.0, 0: 0.5, 2: 0.5}, [-0.9, -0.3, 0.0, 0.3, 0.9])
    raw = td.get(ACTION).requires_grad_(True)
    out = maf(td).get(ACTION)
    (g,) = torch.autograd.grad(out.sum(), raw)
    assert torch.isfinite(g).all() and (g.abs() > 1e-3).all(), g


# ---------------------------------------------------------------------------- checkpoint
def test_shipped_checkpoint_meets_the_targets(maf, heldout):
    assert DEFAULT_CHECKPOINT.is_file() and DEFAULT_CHECKPOINT.stat().st_size < 1_000_000
    res = evaluate_filter(maf, heldout, seed=7)
    assert res["unsafe_with_safe"] > 100
    assert res["left_unsafe"] <= 0.01, res
    assert res["desired_mean_abs_change"] <= 0.02, res
    for c in ("desired", "undesired"):
        assert res[f"grad_{c}_finite"] == 1.0 and res[f"grad_{c}_nonzero"] > 0.99, res


def test_identity_does_not_meet_the_safety_target(heldout):
    # the measurement can fail: without a filter nearly every unsafe action stays unsafe
    res = evaluate_filter(IdentityFilter(), heldout, seed=7)
    assert res["left_unsafe"] == 1.0


def test_checkpoint_roundtrip_and_mismatches(tmp_path, maf):
    path = save_checkpoint(maf, tmp_path / "m.pt")
    again = MAFNet.from_pretrained(path, variant="h1")
    assert again.variant == "h1"
    td = _td((4, 8))
    torch.testing.assert_close(
        MAFNet.from_pretrained(path)(td.clone()).get(ACTION), maf(td.clone()).get(ACTION)
    )
    with pytest.raises(ValueError, match="mask layout"):
        MAFNet.from_pretrained(path, config=AirspaceConfig(max_turn_deg=15.0))
    with pytest.raises(ValueError, match="mask layout"):
        MAFNet.from_pretrained(path, config=AirspaceConfig(n_probes=8))
    with pytest.raises(ValueError, match="mask layout"):
        make_filter("maf", config=AirspaceConfig(n_probes=16), path=path)
    ck = torch.load(path, weights_only=True)
    ck["format_version"] = FORMAT_VERSION + 1
    torch.save(ck, tmp_path / "v.pt")
    with pytest.raises(ValueError, match="format version"):
        MAFNet.from_pretrained(tmp_path / "v.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a MAF-Net checkpoint"):
        MAFNet.from_pretrained(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="pretrain-filter"):
        MAFNet.from_pretrained(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="variant"):
        MAFNet.from_pretrained(path, variant="h4")
    assert not list(tmp_path.glob("*.tmp"))  # the atomic write left no temporary file


def test_bad_shapes_raise(maf):
    for f in (maf, ProjectionFilter(), IdentityFilter()):
        td = _td((4, 8))
        td.set(MASK, torch.ones(4, 8, 8))
        with pytest.raises(ValueError, match="n_bins=12"):
            f(td)
        td = _td((4, 8))
        td.set(ACTION, torch.zeros(4, 8, 2))
        with pytest.raises(ValueError, match="action has shape"):
            f(td)


def test_bad_constructor_values():
    with pytest.raises(ValueError, match="margin_deg"):
        ProjectionFilter(margin_deg=20.0)
    with pytest.raises(ValueError, match="variant"):
        MAFNet(variant="both")
    with pytest.raises(ValueError, match="gate_temperature"):
        MAFNet(gate_temperature=0.0)


# ---------------------------------------------------------------------------- pre-training
def test_pretrain_recipe_writes_a_loadable_checkpoint(tmp_path, monkeypatch):
    from torchrl_maf_recipes.pretrain_filter import main

    monkeypatch.chdir(tmp_path)
    ck = tmp_path / "maf.pt"
    rc = main(
        [
            f"run_dir={tmp_path}",
            f"checkpoint={ck}",
            "data.n_states=3000",
            "data.heldout_states=1000",
            "train.steps=60",
            "train.batch_size=512",
            "train.eval_every=30",
            "progress_bar=false",
            "logger.backend=csv",
        ]
    )
    assert rc == 0
    net = MAFNet.from_pretrained(ck)
    assert net.checkpoint_info["extra"]["train"]["steps"] == 60
    assert (tmp_path / "progress.csv").read_text().count("\n") >= 2


@pytest.mark.parametrize(
    "override,match",
    [
        ("logger.backend=tensorboardx", "logger.backend"),
        ("train.steps=-1", "train.steps"),
        ("data.n_states=0", "data.n_states"),
    ],
)
def test_pretrain_rejects_bad_values(tmp_path, monkeypatch, capsys, override, match):
    from torchrl_maf_recipes.pretrain_filter import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    assert main([f"run_dir={tmp_path}", override]) == 2  # one line, before any work
    err = capsys.readouterr().err.strip()
    assert match in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "mafnet.pt").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_filters_on_cuda(maf):
    td = _td((4, 8)).to("cuda")
    for f in (IdentityFilter(), ProjectionFilter(), MAFNet.from_pretrained(device="cuda")):
        out = f(td.clone()).get(ACTION)
        assert out.device.type == "cuda"
    cpu = maf(_td((4, 8))).get(ACTION)
    torch.testing.assert_close(out.cpu(), cpu, atol=1e-4, rtol=0)


@pytest.mark.slow
def test_closed_loop_maf_cuts_losses_of_straight_line_flying():
    from tensordict.nn import TensorDictSequential

    from torchrl_maf.envs import StormAirspaceEnv
    from torchrl_maf.planners import StraightLinePolicy

    los = {}
    for name in ("identity", "maf"):
        env = StormAirspaceEnv(preset="paper-n8", num_envs=30, seed=0)
        policy = TensorDictSequential(
            StraightLinePolicy(config=env.config), make_filter(name, config=env.config)
        )
        td = env.reset()
        with torch.no_grad():
            while not env.sim.done.all():
                td = env.step(policy(td))["next"]
        oc = env.sim.outcome
        los[name] = float(((oc == 2) | (oc == 3)).mean())
    assert los["identity"] > 0.3  # straight lines do collide in this preset
    assert los["maf"] < 0.5 * los["identity"], los


def test_escape_turn_cuts_storm_losses_in_closed_loop():
    """Straight-line flying behind MAF-Net on 12 stress-n8 scenarios (storms aimed at the
    routes, so aircraft do get cornered): with the escape turn
    (the default) cornered aircraft turn towards the nearest safe bin instead of flying on,
    and far fewer of them end in a storm."""
    from tensordict.nn import TensorDictSequential

    from torchrl_maf.envs import StormAirspaceEnv
    from torchrl_maf.planners import StraightLinePolicy

    storm = {}
    for escape in (False, True):
        env = StormAirspaceEnv(preset="stress-n8", num_envs=12, seed=3, mask_fallback_levels=0)
        filt = make_filter("maf", config=env.config, escape=escape)
        assert filt.escape is escape
        policy = TensorDictSequential(StraightLinePolicy(config=env.config), filt)
        td = env.reset()
        with torch.no_grad():
            while not env.sim.done.all():
                td = env.step(policy(td))["next"]
        storm[escape] = int((env.sim.outcome == 3).sum())
    assert storm[False] >= 5, storm  # the scenarios do corner aircraft
    assert storm[True] <= 0.3 * storm[False], storm
