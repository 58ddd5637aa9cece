"""ChiNet: a Darknet-19-style CNN on RGB+thermal images, a layer-normalised LSTM with
zoneout over time, and fully connected pose heads (Rondao, Aouf, Richardson).

Shapes: images (B, T, C, H, W) float32, any H and W (global pooling); outputs per frame:
position t (B, T, 3) metres (target origin in the camera frame) and rotation r6 (B, T, 6),
the first two columns of R_ct (labkit.core.geometry's 6D convention); Stage 1 also gives class
logits (B, T, K) over viewsphere cells.  docs/chinet.md records every choice the paper
leaves open.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

MODALITY_CHANNELS = {"rgbt": 4, "rgb": 3, "lwir": 1}


@dataclass(frozen=True)
class NetConfig:
    """Sizes.  width: multiplier of Darknet-19's channel counts (1.0 = the paper's);
    hidden: LSTM units (1000 in the paper); arch: 'drcnn' (CNN + LSTM) or 'cnn'.
    position_skip: the position head after the LSTM also reads the frame's CNN features
    (not in the paper, whose heads read the LSTM's output only)."""

    modality: str = "rgbt"
    arch: str = "drcnn"
    width: float = 1.0
    hidden: int = 1000
    lstm_layers: int = 2
    dropout: float = 0.2
    zoneout_h: float = 0.15
    zoneout_c: float = 0.15
    n_classes: int = 1
    position_skip: bool = False


def conv_bn(cin: int, cout: int, k: int, stride: int = 1) -> nn.Sequential:
    """Convolution (no bias), batch norm, leaky ReLU (0.1), as in Darknet."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.LeakyReLU(0.1, inplace=True))


class Residual(nn.Module):
    """x + f(x) around a channel contraction-expansion pair (1x1 down, 3x3 up)."""

    def __init__(self, body: nn.Module):
        super().__init__()
        self.body = body

    def forward(self, x):
        return x + self.body(x)


class Darknet19(nn.Module):
    """Darknet-19 (YOLO9000) modified as ChiNet describes: 7x7 first convolution; each max
    pool replaced by stride 2 in the convolution before it; residual connections around the
    1x1-contraction / 3x3-expansion pairs; global average pooling.  Output (N, out_dim)."""

    # (kernel, channels) per block; a block ends where Darknet-19 had a max pool.
    BLOCKS = [
        [(7, 32)],
        [(3, 64)],
        [(3, 128), (1, 64), (3, 128)],
        [(3, 256), (1, 128), (3, 256)],
        [(3, 512), (1, 256), (3, 512), (1, 256), (3, 512)],
        [(3, 1024), (1, 512), (3, 1024), (1, 512), (3, 1024)],
    ]

    def __init__(self, in_channels: int, width: float = 1.0):
        super().__init__()

        def ch(c):
            return max(8, int(round(c * width)))

        layers: list[nn.Module] = []
        cin = in_channels
        for b, block in enumerate(self.BLOCKS):
            last_block = b == len(self.BLOCKS) - 1
            # First layer of the block, then contraction/expansion pairs.
            k, c = block[0]
            layers.append(conv_bn(cin, ch(c), k, 2 if (len(block) == 1 and not last_block)
                                  else 1))
            cin = ch(c)
            pairs = [(block[i], block[i + 1]) for i in range(1, len(block), 2)]
            for j, ((k1, c1), (k2, c2)) in enumerate(pairs):
                # The block's final convolution takes the pool's stride: no residual there,
                # its output is smaller than its input.
                strided = j == len(pairs) - 1 and not last_block
                pair = nn.Sequential(conv_bn(cin, ch(c1), k1), conv_bn(ch(c1), ch(c2), k2,
                                                                        2 if strided else 1))
                layers.append(pair if strided else Residual(pair))
                cin = ch(c2)
        self.features = nn.Sequential(*layers)
        self.out_dim = cin

    def forward(self, x):
        if x.is_cuda:  # NHWC convolutions (tensor cores); a no-op layout hint on the CPU
            x = x.contiguous(memory_format=torch.channels_last)
        return self.features(x).mean(dim=(2, 3))


class LNLSTMCell(nn.Module):
    """LSTM cell with separate layer norms of W^h h and W^x x, layer norm of the cell state
    before tanh, and zoneout of hidden and cell states (the paper's equations).

    Training: each unit keeps its previous value with probability p.  Evaluation: the
    expectation, p * old + (1 - p) * new, so inference is deterministic."""

    def __init__(self, input_size: int, hidden: int, zoneout_h: float, zoneout_c: float):
        super().__init__()
        self.hidden = hidden
        self.wx = nn.Linear(input_size, 4 * hidden, bias=False)
        self.wh = nn.Linear(hidden, 4 * hidden, bias=False)
        self.ln_x = nn.LayerNorm(4 * hidden)
        self.ln_h = nn.LayerNorm(4 * hidden)
        self.ln_c = nn.LayerNorm(hidden)
        self.zh, self.zc = zoneout_h, zoneout_c
        with torch.no_grad():  # forget-gate bias 1: remember by default at the start
            self.ln_x.bias[:hidden].fill_(1.0)

    def _zoneout(self, old, new, p):
        if p <= 0:
            return new
        if self.training:
            keep = torch.empty_like(new).bernoulli_(p)
            return keep * old + (1 - keep) * new
        return p * old + (1 - p) * new

    def forward(self, x, state):
        h, c = state
        gates = self.ln_h(self.wh(h)) + self.ln_x(self.wx(x))
        f, i, o, g = gates.chunk(4, dim=-1)
        c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        c = self._zoneout(c, c_new, self.zc)
        h_new = torch.sigmoid(o) * torch.tanh(self.ln_c(c))
        h = self._zoneout(h, h_new, self.zh)
        return h, (h, c)


class Recurrent(nn.Module):
    """Stacked LN-LSTM layers with residual connections between layers of equal size."""

    def __init__(self, input_size: int, hidden: int, layers: int, zh: float, zc: float):
        super().__init__()
        self.cells = nn.ModuleList(
            [LNLSTMCell(input_size if i == 0 else hidden, hidden, zh, zc) for i in range(layers)])
        self.hidden = hidden

    def initial_state(self, batch: int, device=None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        z = torch.zeros(batch, self.hidden, device=device)
        return [(z, z) for _ in self.cells]

    def forward(self, x, state=None, keep_state_at: int | None = None):
        """x (B, T, F) -> (B, T, hidden), final state (and the state after
        ``keep_state_at`` steps, for overlapping truncated-BPTT windows)."""
        B, T, _ = x.shape
        state = state or self.initial_state(B, x.device)
        outs, kept = [], None
        for t in range(T):
            inp = x[:, t]
            new_state = []
            for li, cell in enumerate(self.cells):
                out, st = cell(inp, state[li])
                inp = out + inp if li > 0 else out
                new_state.append(st)
            state = new_state
            outs.append(inp)
            if keep_state_at is not None and t + 1 == keep_state_at:
                kept = state
        return torch.stack(outs, 1), state, kept


class ChiNet(nn.Module):
    """The whole network.

    forward(images (B, T, C, H, W), state, head) -> dict with 't' (B, T, 3), 'r6' (B, T, 6)
    or 'logits' (B, T, K), and 'state'.  head: 'cls' (Stage 1: attitude class and position
    on the CNN features), 'cnn' (pose on the CNN features: the CNN arch, and Stage 2's CNN
    step) or 'rnn' (pose after the LSTM; the default for drcnn).
    """

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.cnn = Darknet19(MODALITY_CHANNELS[cfg.modality], cfg.width)
        feat = self.cnn.out_dim
        self.dropout = nn.Dropout(cfg.dropout)
        # Built in the order the stages train them, so the recurrent part's sizes do not
        # change the initial weights of the CNN and its heads.
        self.heads = nn.ModuleDict({
            "cls_logits": nn.Linear(feat, max(cfg.n_classes, 1)),
            "cls_t": nn.Linear(feat, 3),
            "cnn_t": nn.Linear(feat, 3),
            "cnn_r6": nn.Linear(feat, 6),
        })
        self.rnn = (Recurrent(feat, cfg.hidden, cfg.lstm_layers, cfg.zoneout_h, cfg.zoneout_c)
                    if cfg.arch == "drcnn" else None)
        if self.rnn is not None:
            self.heads["rnn_t"] = nn.Linear(cfg.hidden + (feat if cfg.position_skip else 0), 3)
            self.heads["rnn_r6"] = nn.Linear(cfg.hidden, 6)
        # Positions are learned in units of the training set's range scale (set by the
        # trainer, kept in the state dict) and returned in metres: a head that starts near
        # 1 reaches a 50 m target as easily as a 3 m one.
        self.register_buffer("position_scale_m", torch.tensor(1.0))
        with torch.no_grad():
            # Start from the identity rotation and a target one range scale ahead.
            for name, head in self.heads.items():
                if name.endswith("_r6"):
                    head.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0]))
                elif name.endswith("_t"):
                    head.bias.copy_(torch.tensor([0.0, 0.0, 1.0]))

    @property
    def default_head(self) -> str:
        return "rnn" if self.rnn is not None else "cnn"

    def features(self, images):
        B, T = images.shape[:2]
        f = self.cnn(images.flatten(0, 1))
        return self.dropout(f).view(B, T, -1)

    def forward(self, images=None, state=None, head: str | None = None, keep_state_at=None,
                features=None):
        head = head or self.default_head
        f = self.features(images) if features is None else features
        s = self.position_scale_m
        if head == "cls":
            return {"t": self.heads["cls_t"](f) * s, "logits": self.heads["cls_logits"](f),
                    "state": None}
        if head == "cnn":
            return {"t": self.heads["cnn_t"](f) * s, "r6": self.heads["cnn_r6"](f),
                    "state": None}
        h, state, kept = self.rnn(f, state, keep_state_at)
        h_t = torch.cat([h, f], dim=-1) if self.cfg.position_skip else h
        return {"t": self.heads["rnn_t"](h_t) * s, "r6": self.heads["rnn_r6"](h),
                "state": state, "kept": kept}

    @torch.no_grad()
    def position_head_from_cnn(self) -> None:
        """With ``position_skip``: the position head after the LSTM starts as the CNN's
        (the LSTM's share zero), so the recurrent stage begins at the per-frame position
        and learns what time adds to it."""
        rnn, cnn = self.heads["rnn_t"], self.heads["cnn_t"]
        rnn.weight.zero_()
        rnn.weight[:, self.cfg.hidden:] = cnn.weight
        rnn.bias.copy_(cnn.bias)
