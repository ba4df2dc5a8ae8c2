"""The paper's agent in PyTorch: backbone, per-command two-stage ViT, CCM.

Owns the modules and their forward passes, in the form the bundle exports them
(batch-first, explicit attention so the state token's attention map is an
output). It does no I/O and knows nothing of ONNX; `bundle.py` exports it.

Shapes (paper defaults): image [B, 3, 88, 200] → backbone → features
[B, 72, 64] (tokens in row-major order of the 4 × 18 feature map: token
``h * 18 + w``). Per command, stage 1 takes (features, state [B, 4]) and gives
(seq [B, 73, 64], stop [B, 3], attention [B, 72]); stage 2 takes seq and gives
(controls [B, 3], attention [B, 72]). The CCM maps (steer, throttle, brake,
speed) [B, 4] to the next speed [B, 1].

Attention maps (our reading of "Built-in Explainability"): the last encoder
layer's attention of token 0 (the state token) over the 72 visual tokens,
averaged over the heads, then renormalised over those 72 tokens so that each
map is a distribution (the weight token 0 gives itself is dropped).

Stage 2 does not add a second positional embedding: it consumes stage 1's
output sequence as is, token 0 being the propagated state token.

Where the state enters (``model.state_into``; our switch, not the paper's):
``stage1``, the paper's, puts the lifted state in token 0 of stage 1, so the
stop/go stage sees the speed, and stage 2 gets it through stage 1's output.
``stage2``: stage 1's token 0 is the lift of a zero state (the lifts' biases:
a learned constant token, a class token), so the stop/go stage decides from
the image alone; the lifted state is added to token 0 of the sequence after
stage 1's encoder and its stop head, and only the command stage reads it.
The parameters and the bundle's contract (stage 1 takes the state, stage 2
the sequence) are the same in both.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import CONTROL_ORDER, STOP_ORDER, ModelConfig

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "elu": nn.ELU,
    "gelu": nn.GELU,
    "relu": nn.ReLU,
    "sigmoid": nn.Sigmoid,
    "tanh": nn.Tanh,
    "identity": nn.Identity,
}


def activation(name: str) -> nn.Module:
    """The activation module named in the config."""
    try:
        return _ACTIVATIONS[name]()
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; known: {sorted(_ACTIVATIONS)}") from None


class Backbone(nn.Module):
    """Five unpadded convolutions with ELU; flattens the map into tokens."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c, k, s in zip(cfg.conv_channels, cfg.conv_kernels, cfg.conv_strides):
            layers += [nn.Conv2d(c_in, c, k, stride=s), activation(cfg.conv_activation)]
            c_in = c
        self.convs = nn.Sequential(*layers)

    def forward(self, image: Tensor) -> Tensor:
        f = self.convs(image)  # [B, C, Hf, Wf]
        return f.flatten(2).transpose(1, 2)  # [B, Hf*Wf, C]


class Attention(nn.Module):
    """Multi-head self-attention with per-head width; returns the weights too."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.heads = cfg.heads
        self.dim_head = cfg.dim_head
        self.scale = cfg.dim_head**-0.5
        self.norm = nn.LayerNorm(cfg.dim)
        self.qkv = nn.Linear(cfg.dim, 3 * cfg.inner_dim, bias=False)
        self.out = nn.Linear(cfg.inner_dim, cfg.dim)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        b, n, _ = x.shape
        qkv = self.qkv(self.norm(x)).reshape(b, n, 3, self.heads, self.dim_head)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B, H, N, dh]
        attn = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * self.scale, dim=-1)
        y = torch.matmul(self.drop(attn), v)  # [B, H, N, dh]
        y = y.transpose(1, 2).reshape(b, n, self.heads * self.dim_head)
        return self.drop(self.out(y)), attn


class FeedForward(nn.Module):
    """Pre-norm MLP of the encoder layer."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(cfg.dim),
            nn.Linear(cfg.dim, cfg.mlp_dim),
            activation(cfg.mlp_activation),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.mlp_dim, cfg.dim),
            nn.Dropout(cfg.dropout),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class Encoder(nn.Module):
    """`depth` pre-norm layers and a final LayerNorm; also returns token 0's map."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(nn.ModuleList([Attention(cfg), FeedForward(cfg)]) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        attn = x.new_zeros(())
        for att, ff in self.layers:
            y, attn = att(x)
            x = x + y
            x = x + ff(x)
        # Token 0's attention over the visual tokens, mean over heads, renormalised.
        a = attn[:, :, 0, 1:].mean(dim=1)
        a = a / a.sum(dim=-1, keepdim=True)
        return self.norm(x), a


def _head(cfg: ModelConfig, outputs: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(cfg.dim, cfg.head_hidden),
        activation(cfg.head_activation),
        nn.Linear(cfg.head_hidden, outputs),
    )


def _lift(stage: nn.Module, state: Tensor) -> Tensor:
    """The state token: each scalar (the masked ones zeroed) lifted to D / 4: [B, D]."""
    state = state * stage.state_mask
    return torch.cat([lift(state[:, i : i + 1]) for i, lift in enumerate(stage.state_lift)], dim=-1)


def _embed(stage: nn.Module, features: Tensor, x_state: Tensor) -> Tensor:
    """The state token before the projected visual tokens, plus the
    positional embedding: [B, N + 1, D]."""
    tokens = stage.projection(features)
    return torch.cat([x_state.unsqueeze(1), tokens], dim=1) + stage.pos_embedding


def _embedding(stage: nn.Module, cfg: ModelConfig) -> None:
    stage.projection = nn.Linear(cfg.feature_channels, cfg.dim)
    lift = cfg.dim // cfg.state_size
    stage.state_lift = nn.ModuleList(nn.Linear(1, lift) for _ in range(cfg.state_size))
    stage.pos_embedding = nn.Parameter(torch.randn(1, cfg.num_tokens + 1, cfg.dim) * 0.02)
    # Speed only (``previous_controls = false``): the previous controls reach
    # the graph and are zeroed here. Not a parameter, not saved: the config says it.
    mask = torch.tensor([1.0] + [1.0 if cfg.previous_controls else 0.0] * (cfg.state_size - 1))
    stage.register_buffer("state_mask", mask, persistent=False)


def _controls(stage: nn.Module, token: Tensor) -> Tensor:
    raw = stage.head(token)
    return torch.cat([stage.steer_act(raw[:, :1]), stage.pedal_act(raw[:, 1:])], dim=-1)


class Stage1(nn.Module):
    """Tokens + state token → encoder → stop intentions from token 0."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        _embedding(self, cfg)
        self.encoder = Encoder(cfg)
        self.head = _head(cfg, len(STOP_ORDER))
        self.out_act = activation(cfg.stop_activation)
        self.state_after = cfg.state_into == "stage2"

    def forward(self, features: Tensor, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if not self.state_after:
            seq, attention = self.encoder(_embed(self, features, _lift(self, state)))
            return seq, self.out_act(self.head(seq[:, 0])), attention
        # The stop/go stage on a state-free token 0 (``state * 0``, not a
        # constant: the graph keeps its input and a NaN in the state stays
        # a NaN in every output); the state joins after its stop head.
        seq, attention = self.encoder(_embed(self, features, _lift(self, state * 0.0)))
        stop = self.out_act(self.head(seq[:, 0]))
        seq = torch.cat([(seq[:, 0] + _lift(self, state)).unsqueeze(1), seq[:, 1:]], dim=1)
        return seq, stop, attention


class SingleStage(nn.Module):
    """The single-stage ablation: the command stage on the backbone tokens
    (state token, projection and positional embedding as stage 1 has them),
    steer, throttle and brake from token 0; no stop intentions."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        _embedding(self, cfg)
        self.encoder = Encoder(cfg)
        self.head = _head(cfg, len(CONTROL_ORDER))
        self.steer_act = activation(cfg.steer_activation)
        self.pedal_act = activation(cfg.pedal_activation)

    def forward(self, features: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        out, attention = self.encoder(_embed(self, features, _lift(self, state)))
        return _controls(self, out[:, 0]), attention


class SingleStageEmbedding(nn.Module):
    """A single stage's first bundle part: (features, state) → (seq, stop, attention),
    with stop zero (the model has no stop intentions) and attention uniform."""

    def __init__(self, stage: SingleStage) -> None:
        super().__init__()
        self.projection = stage.projection
        self.state_lift = stage.state_lift
        self.pos_embedding = stage.pos_embedding
        self.register_buffer("state_mask", stage.state_mask, persistent=False)

    def forward(self, features: Tensor, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        seq = _embed(self, features, _lift(self, state))
        stop = features[:, 0, : len(STOP_ORDER)] * 0.0
        attention = features[:, :, 0] * 0.0 + 1.0 / features.shape[1]
        return seq, stop, attention


class SingleStageCommand(nn.Module):
    """A single stage's second bundle part: seq → (controls, attention)."""

    def __init__(self, stage: SingleStage) -> None:
        super().__init__()
        self.encoder = stage.encoder
        self.head = stage.head
        self.steer_act = stage.steer_act
        self.pedal_act = stage.pedal_act

    def forward(self, seq: Tensor) -> tuple[Tensor, Tensor]:
        out, attention = self.encoder(seq)
        return _controls(self, out[:, 0]), attention


class Stage2(nn.Module):
    """Stage 1's sequence → encoder → steer, throttle, brake from token 0."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.encoder = Encoder(cfg)
        self.head = _head(cfg, len(CONTROL_ORDER))
        self.steer_act = activation(cfg.steer_activation)
        self.pedal_act = activation(cfg.pedal_activation)

    def forward(self, seq: Tensor) -> tuple[Tensor, Tensor]:
        out, attention = self.encoder(seq)
        return _controls(self, out[:, 0]), attention


class Branch(nn.Module):
    """One high-level command's two stages (``stage1``, ``stage2``), or its
    one stage (``stage``) in the single-stage ablation (``cfg.stages == 1``)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.stages == 1:
            self.stage = SingleStage(cfg)
        else:
            self.stage1 = Stage1(cfg)
            self.stage2 = Stage2(cfg)

    def forward(self, features: Tensor, state: Tensor) -> dict[str, Tensor]:
        """stop (zeros in the single-stage model, which has none), controls,
        attention1 (the first stage's map; the single stage's own) and
        attention2 (the command stage's map), and seq (two stages only)."""
        if hasattr(self, "stage"):
            controls, attention = self.stage(features, state)
            stop = controls.new_zeros(controls.shape[0], len(STOP_ORDER))
            return {"stop": stop, "controls": controls, "attention1": attention, "attention2": attention}
        seq, stop, attention1 = self.stage1(features, state)
        controls, attention2 = self.stage2(seq)
        return {"seq": seq, "stop": stop, "controls": controls, "attention1": attention1, "attention2": attention2}


class CCM(nn.Module):
    """Command Coherency Module: (steer, throttle, brake, speed_t) → speed_t+1."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        sizes = [4] + [cfg.ccm_hidden] * (cfg.ccm_layers - 1) + [1]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(zip(sizes, sizes[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(sizes) - 2:
                layers.append(activation(cfg.ccm_activation))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class Agent(nn.Module):
    """The whole model: shared backbone, one branch per command, the CCM."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.branches = nn.ModuleDict({name: Branch(cfg) for name in cfg.commands})
        self.ccm = CCM(cfg)

    def forward_command(self, image: Tensor, state: Tensor, command: str) -> dict[str, Tensor]:
        """Every output of one branch, as the bundle's parts chain them."""
        features = self.backbone(image)
        return {"features": features, **self.branches[command](features, state)}

    def forward(self, image: Tensor, state: Tensor, command_index: Tensor) -> dict[str, Tensor]:
        """Training forward: each sample goes through the branch of its command.

        ``command_index`` [B] holds indices into ``cfg.commands``. Returns
        stop [B, 3], controls [B, 3], attention1/2 [B, 72], and the
        backbone's features [B, 72, C] (for training-only heads).
        """
        features = self.backbone(image)
        b = image.shape[0]
        out = {
            "stop": features.new_zeros(b, len(STOP_ORDER)),
            "controls": features.new_zeros(b, len(CONTROL_ORDER)),
            "attention1": features.new_zeros(b, self.cfg.num_tokens),
            "attention2": features.new_zeros(b, self.cfg.num_tokens),
        }
        for i, name in enumerate(self.cfg.commands):
            mask = command_index == i
            if not bool(mask.any()):
                continue
            got = self.branches[name](features[mask], state[mask])
            for key in out:
                out[key] = out[key].index_put((mask,), got[key])
        out["features"] = features
        return out


def count_parameters(module: nn.Module) -> int:
    """Number of scalar parameters of a module."""
    return sum(p.numel() for p in module.parameters())


def build(cfg: ModelConfig, seed: int) -> Agent:
    """A randomly initialised agent, identical for the same seed and torch version."""
    gen_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        agent = Agent(cfg)
    finally:
        torch.random.set_rng_state(gen_state)
    return agent.eval()
