"""The model's shapes, parameter counts, attention maps and determinism."""

from __future__ import annotations

import pytest
import torch
from statedrive_export.config import COMMAND_CODES, COMMAND_NAMES, ConfigError, ModelConfig
from statedrive_export.model import Agent, build, count_parameters


def test_paper_defaults():
    cfg = ModelConfig()
    assert (cfg.depth, cfg.heads, cfg.dim, cfg.dim_head, cfg.mlp_dim) == (4, 3, 64, 64, 128)
    assert COMMAND_CODES == {"follow_lane": 2, "left": 3, "right": 4, "straight": 5}
    assert cfg.commands == COMMAND_NAMES


def test_backbone_gives_64x4x18_and_72_tokens(agent):
    image = torch.rand(2, 3, 88, 200)
    fmap = agent.backbone.convs(image)
    assert tuple(fmap.shape) == (2, 64, 4, 18)
    tokens = agent.backbone(image)
    assert tuple(tokens.shape) == (2, 72, 64)
    # Token i is feature-map cell (i // 18, i % 18).
    assert torch.equal(tokens[:, 2 * 18 + 7], fmap[:, :, 2, 7])


def test_parameter_counts_match_the_formula(agent):
    cfg = agent.cfg
    # Hand-derived for the paper's backbone: sum of c_in*c_out*k*k + c_out.
    assert cfg.backbone_parameters() == 3 * 24 * 25 + 24 + 24 * 36 * 25 + 36 + 36 * 48 * 25 + 48 + 48 * 64 * 9 + 64 + 64 * 64 * 9 + 64
    assert count_parameters(agent.backbone) == cfg.backbone_parameters()
    assert count_parameters(agent.ccm) == cfg.ccm_parameters()
    for name in COMMAND_NAMES:
        branch = agent.branches[name]
        assert count_parameters(branch.stage1) == cfg.stage1_parameters()
        assert count_parameters(branch.stage2) == cfg.stage2_parameters()
    assert count_parameters(agent) == cfg.total_parameters()
    # The design measured about 2.30 M parameters (docs/model.md).
    assert 2.2e6 < cfg.total_parameters() < 2.4e6


@pytest.mark.parametrize("cfg", [ModelConfig(depth=2, heads=2, dim_head=32, mlp_dim=96), ModelConfig(ccm_hidden=16, ccm_layers=4)])
def test_parameter_formula_holds_for_other_configs(cfg):
    agent = Agent(cfg)
    assert count_parameters(agent) == cfg.total_parameters()


@pytest.mark.parametrize("command", COMMAND_NAMES)
def test_attention_maps_are_distributions_over_72_tokens(agent, command):
    torch.manual_seed(0)
    with torch.no_grad():
        out = agent.forward_command(torch.rand(3, 3, 88, 200), torch.rand(3, 4) * torch.tensor([10, 1, 1, 1]), command)
    for key in ("attention1", "attention2"):
        a = out[key]
        assert tuple(a.shape) == (3, 72)
        assert bool((a >= 0).all())
        assert torch.allclose(a.sum(-1), torch.ones(3), atol=1e-6)
    assert bool(((out["stop"] >= 0) & (out["stop"] <= 1)).all())
    steer, pedals = out["controls"][:, 0], out["controls"][:, 1:]
    assert bool(((steer >= -1) & (steer <= 1)).all()) and bool(((pedals >= 0) & (pedals <= 1)).all())


def test_init_is_deterministic_per_seed():
    a, b, c = build(ModelConfig(), 3), build(ModelConfig(), 3), build(ModelConfig(), 4)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_training_forward_routes_each_sample_to_its_branch_and_trains(agent):
    torch.manual_seed(1)
    image, state = torch.rand(4, 3, 88, 200), torch.rand(4, 4)
    index = torch.tensor([0, 3, 3, 1])
    out = agent(image, state, index)
    for i, k in enumerate(index.tolist()):
        one = agent.forward_command(image[i : i + 1], state[i : i + 1], COMMAND_NAMES[k])
        assert torch.allclose(out["controls"][i], one["controls"][0], atol=1e-6)
        assert torch.allclose(out["stop"][i], one["stop"][0], atol=1e-6)
    loss = out["controls"].sum() + out["stop"].sum() + agent.ccm(torch.rand(4, 4)).sum()
    loss.backward()
    assert agent.backbone.convs[0].weight.grad is not None
    assert agent.branches["straight"].stage1.state_lift[0].weight.grad is not None
    assert agent.branches["right"].stage1.projection.weight.grad is None  # branch not used
    agent.zero_grad(set_to_none=True)


@pytest.mark.parametrize("stages", [1, 2])
def test_speed_only_state_ignores_the_previous_controls(stages):
    image = torch.rand(2, 3, 88, 200)
    state = torch.tensor([[3.0, 0.4, 0.7, 0.0], [1.0, -0.5, 0.0, 1.0]])
    other = state.clone()
    other[:, 1:] = torch.tensor([[-0.9, 0.0, 1.0], [0.3, 1.0, 0.0]])
    speed_only = build(ModelConfig(previous_controls=False, stages=stages), 0).eval()
    full = build(ModelConfig(stages=stages), 0).eval()
    with torch.no_grad():
        a, b = (speed_only.forward_command(image, s, "left") for s in (state, other))
        assert all(torch.equal(a[k], b[k]) for k in a)
        c, d = (full.forward_command(image, s, "left") for s in (state, other))
        assert not torch.allclose(c["controls"], d["controls"])
        faster = state.clone()
        faster[:, 0] += 5.0
        assert not torch.allclose(a["controls"], speed_only.forward_command(image, faster, "left")["controls"])
    # Same parameters, same checkpoint keys: the switch is the config's, not the weights'.
    assert speed_only.state_dict().keys() == full.state_dict().keys()


def test_state_into_stage2_keeps_the_state_from_the_stop_stage_and_gives_it_to_the_command_stage():
    image = torch.rand(2, 3, 88, 200)
    state = torch.tensor([[0.0, 0.4, 0.7, 0.0], [1.0, -0.5, 0.0, 1.0]])
    faster = state.clone()
    faster[:, 0] += 5.0
    after = build(ModelConfig(state_into="stage2"), 0).eval()
    before = build(ModelConfig(), 0).eval()
    with torch.no_grad():
        a, b = (after.forward_command(image, s, "left") for s in (state, faster))
        # The stop/go stage's verdict and its map do not move with the speed ...
        assert torch.equal(a["stop"], b["stop"]) and torch.equal(a["attention1"], b["attention1"])
        # ... the command stage's controls do, and so does the paper's stop stage.
        assert not torch.allclose(a["controls"], b["controls"])
        c, d = (before.forward_command(image, s, "left") for s in (state, faster))
        assert not torch.allclose(c["stop"], d["stop"])
        # Only token 0 of the sequence carries the state.
        assert torch.equal(a["seq"][:, 1:], b["seq"][:, 1:]) and not torch.allclose(a["seq"][:, 0], b["seq"][:, 0])
        # A NaN in the state is a NaN in every output, as in the paper's wiring.
        bad = state.clone()
        bad[0, 0] = float("nan")
        n = after.forward_command(image, bad, "left")
        assert torch.isnan(n["stop"][0]).all() and torch.isnan(n["controls"][0]).all()
        assert not torch.isnan(n["stop"][1]).any()
    # Same parameters, same checkpoint keys: a fine-tune may change the wiring.
    assert after.state_dict().keys() == before.state_dict().keys()


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="state_into"):
        ModelConfig(state_into="stage3")
    with pytest.raises(ConfigError, match="two stages"):
        ModelConfig(state_into="stage2", stages=1)
    with pytest.raises(ConfigError, match="previous_controls"):
        ModelConfig(previous_controls=1)
    with pytest.raises(ConfigError, match="dim"):
        ModelConfig(dim=66)
    with pytest.raises(ConfigError, match="unknown command"):
        ModelConfig(commands=("follow_lane", "u_turn"))
    with pytest.raises(ConfigError, match="unknown field"):
        ModelConfig.from_dict({"depht": 4})
    assert ModelConfig.from_dict(ModelConfig().to_dict()) == ModelConfig()


def test_the_configs_activation_names_are_the_models():
    from statedrive_export import config, model

    assert set(config.ACTIVATIONS) == set(model._ACTIVATIONS)
