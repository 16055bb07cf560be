"""Frozen expert teachers for Stage 2 (paper §3.3, appendix A.2).

Two teachers turn frames into dense token features; Stage 2 pools the features of the *future*
frames into as many tokens as the matching expert group and aligns the VLM's expert states to them.

* **Semantic** — a V-JEPA 2 encoder (transformers ``VJEPA2Model``). The tiny preset builds it from a
  config and trains it here with the JEPA objective: the student encoder sees only the context
  patches of a frame, the predictor predicts the features that an EMA copy of the encoder (the
  target encoder) gives at the masked patches; loss = SmoothL1 on layer-normed targets. The full
  preset loads V-JEPA 2 weights by local path or hub id (``jepa_model``) and keeps them frozen.
  The teacher's features are the *target* (EMA) encoder's outputs.
* **Geometric** — no VGGT package exists, so :class:`GeoTeacher` is a small conv encoder of our own
  that learns, from the image alone, the simulator's geometry rasterised in the frame's ego view:
  drivable area, lane boundaries, agent occupancy, distance to the nearest lane centre and to the
  nearest agent (:func:`rasterize_geometry`, computed from the Scene's lanes/agents, no env needed).
  Its bottleneck tokens are the features.

Frames are ``uint8 (B, F, 3, h, w)``, ego-centred top-down, +x up the image and +y to the right
(:mod:`coworld_rl.testing` renders the same view). ``view_metres`` is the image's side in metres.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from coworld_rl.checkpoint import CheckpointError, find_checkpoint, load_checkpoint
from coworld_rl.frames import ego_to_world_points, world_to_ego_points
from coworld_rl.types import DT_PLAN, DT_SIM, T_PLAN

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
GEO_CHANNELS = ("drivable", "lane_boundary", "occupancy", "dist_lane", "dist_agent")
"""Raster channels the geometric teacher predicts: three binary masks and two clipped distances."""


# =========================================================================================== config
@dataclass
class JEPAConfig:
    """The V-JEPA 2 semantic teacher."""

    image_size: int = 64
    """Frames are resized to this square crop (``crop_size``)."""
    patch_size: int = 8
    """Spatial patch (tokens per frame = (image_size / patch_size)^2)."""
    hidden_size: int = 64
    """Encoder width = d_jepa (tiny preset only; the full preset reads it from the weights)."""
    num_layers: int = 2
    """Encoder layers."""
    num_heads: int = 4
    """Encoder attention heads."""
    pred_hidden_size: int = 64
    """Predictor width."""
    pred_num_layers: int = 2
    """Predictor layers."""
    mask_ratio: float = 0.6
    """Fraction of a frame's patches the predictor must predict (the student never sees them)."""
    ema: float = 0.99
    """EMA rate of the target encoder."""
    jepa_model: str = ""
    """Full preset: local path or hub id of V-JEPA 2 weights (e.g. ``facebook/vjepa2-vitl-fpc64-256``).
    Empty = build the tiny config from scratch and train it."""

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(
                f"JEPAConfig.image_size {self.image_size} must be a multiple of patch_size {self.patch_size}"
            )
        if not 0.0 < self.mask_ratio < 1.0:
            raise ValueError(f"JEPAConfig.mask_ratio must be in (0, 1), got {self.mask_ratio}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"JEPAConfig.ema must be in [0, 1), got {self.ema}")
        if self.hidden_size % self.num_heads:
            raise ValueError(
                f"JEPAConfig.hidden_size {self.hidden_size} must be divisible by num_heads {self.num_heads}"
            )


@dataclass
class GeoConfig:
    """The geometric teacher (our own small conv encoder)."""

    image_size: int = 64
    """Frames are resized to this square size; features come at image_size / 8 per side."""
    width: int = 16
    """Channels of the first conv stage (the second has twice as many)."""
    feature_dim: int = 64
    """d_geo: channels of the bottleneck tokens (the features)."""
    raster_size: int = 16
    """Side of the predicted geometry raster (must be image_size / 4)."""
    view_metres: float = 64.0
    """Side of the frame in metres (the renderer's view; raster pixels map to ego-frame metres)."""
    dist_clip_lane: float = 4.0
    """Distance to the nearest lane centre is clipped here and divided by it."""
    dist_clip_agent: float = 20.0
    """Distance to the nearest agent is clipped here and divided by it."""
    boundary_width: float = 0.75
    """Half-width (m) of the lane-boundary band around |d| = lane width / 2."""
    lane_stride: int = 4
    """Rasterise lanes from every n-th polyline point (speed; see :func:`rasterize_geometry`)."""

    def __post_init__(self) -> None:
        if self.image_size % 8:
            raise ValueError(f"GeoConfig.image_size must be a multiple of 8, got {self.image_size}")
        if self.raster_size * 4 != self.image_size:
            raise ValueError(
                f"GeoConfig.raster_size must be image_size/4 = {self.image_size // 4}, got {self.raster_size}"
            )
        if self.view_metres <= 0:
            raise ValueError(f"GeoConfig.view_metres must be > 0, got {self.view_metres}")
        if self.lane_stride < 1:
            raise ValueError(f"GeoConfig.lane_stride must be >= 1, got {self.lane_stride}")


@dataclass
class TeachersConfig:
    """Both teachers (stored in the teachers checkpoint's config.json under ``teachers``)."""

    jepa: JEPAConfig = field(default_factory=JEPAConfig)
    """Semantic teacher."""
    geo: GeoConfig = field(default_factory=GeoConfig)
    """Geometric teacher."""
    w_jepa: float = 1.0
    """Weight of the JEPA loss while training the teachers."""
    w_geo: float = 1.0
    """Weight of the geometry loss while training the teachers."""


# =========================================================================================== helpers
def frames_to_float(frames_u8: Tensor, size: int, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> Tensor:
    """uint8 (N, 3, h, w) -> float (N, 3, size, size), resized (bilinear, antialiased) and normalised."""
    x = frames_u8.float() / 255.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    m = torch.tensor(mean, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s


def pool_tokens(feats: Tensor, n: int) -> Tensor:
    """Pool dense teacher features to exactly ``n`` tokens (paper A.2, "token-level alignment").

    ``feats (B, F, n_tok, d)`` is read as one time-ordered sequence of F·n_tok tokens and averaged
    in ``n`` contiguous chunks (adaptive average pooling), so token k summarises an interval of
    future time (for n = F, token k is frame k's spatial mean). Returns ``(B, n, d)``; n = 0 gives
    ``(B, 0, d)``.
    """
    b, f, t, d = feats.shape
    if n == 0:
        return feats.new_zeros(b, 0, d)
    seq = feats.reshape(b, f * t, d).transpose(1, 2)  # (B, d, F·n_tok)
    return F.adaptive_avg_pool1d(seq, n).transpose(1, 2)


def frame_poses(history: Tensor, future: Tensor) -> Tensor:
    """(B, 1+T, 3) ego poses of the current frame and the T future frames, current ego frame."""
    return torch.cat([history[:, -1:], future], 1)


def _segment_distance(ap: Tensor, ab: Tensor) -> Tensor:
    """Distance from points to segments, given ``ap`` (point - segment start) and ``ab`` (segment
    end - start), broadcast over leading dims, ``(..., 2)`` -> ``(...)``."""
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-6)).clamp(0, 1)
    return (ap - t[..., None] * ab).norm(dim=-1)


def _segments_in_view(a: Tensor, bb: Tensor, ok: Tensor, half_w: Tensor, centres: Tensor, radius: float):
    """The lane segments ``a -> bb`` (``(B, S, 2)``, with ``ok``, ``half_w (B, S)``) that come within
    ``radius`` of one of the frame centres ``(B, K, 2)``, packed to the front and cut to the longest
    kept count (at least one; the packing's filler is marked not ok).

    Exact for :func:`rasterize_geometry`: every pixel lies within the view's half-diagonal of its
    frame's centre, so a segment farther than that plus the largest distance a channel can tell
    apart (the lane half-width and boundary band, the lane-distance clip) changes no pixel. Cities
    and roundabouts hold many times the segments that one 64 m view sees; this is most of the
    teachers' preparation time.
    """
    d = _segment_distance(centres[:, :, None] - a[:, None], (bb - a)[:, None])  # (B, K, S)
    near = (d <= radius + 1.0).any(1) & ok  # 1 m of slack for rounding
    n = max(int(near.sum(1).max()) if near.numel() else 0, 1)
    order = torch.argsort((~near).to(torch.int8), dim=1, stable=True)[:, :n]  # kept segments first, in order
    if order.shape[1] < n:  # no segment at all: one filler column
        return (
            a.new_zeros(a.shape[0], n, 2),
            a.new_zeros(a.shape[0], n, 2),
            ok.new_zeros(ok.shape[0], n),
            half_w.new_zeros(half_w.shape[0], n),
        )

    def take(x: Tensor) -> Tensor:
        return x.gather(1, order[..., None].expand(-1, -1, x.shape[-1]) if x.dim() == 3 else order)

    return take(a), take(bb), take(near), take(half_w)


def rasterize_geometry(
    lanes: Tensor,
    lanes_valid: Tensor,
    lane_widths: Tensor,
    agents: Tensor,
    agents_valid: Tensor,
    poses: Tensor,
    cfg: GeoConfig,
) -> Tensor:
    """Geometry targets of frames seen from ``poses`` (raster in each frame's ego view).

    ``lanes (B, L, P, 2)``, ``lanes_valid (B, L, P)``, ``lane_widths (B, L, P)`` are in the current
    ego frame; ``agents (B, K, N, 5)`` / ``agents_valid (B, K, N)`` are the boxes at the K frame
    times; ``poses (B, K, 3)`` the ego pose at each frame. Returns ``(B, K, 5, R, R)`` float with the
    channels of :data:`GEO_CHANNELS`. Pixel (r, c) is at x = (R/2 - r - 0.5)·m, y = (c + 0.5 - R/2)·m.
    """
    b, k = poses.shape[:2]
    r = cfg.raster_size
    m = cfg.view_metres / r
    idx = torch.arange(r, device=poses.device, dtype=torch.float32) + 0.5
    xs = (r / 2 - idx) * m
    ys = (idx - r / 2) * m
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1).reshape(1, 1, r * r, 2)
    pts = ego_to_world_points(grid, poses[:, :, None, :])  # (B, K, R², 2) in the current ego frame

    # lanes as segments between consecutive valid points, every lane_stride-th point (chords of
    # lane_stride x 2 m: exact on straight lanes, < 0.5 m off on a 20 m radius, below a raster pixel)
    stride = cfg.lane_stride
    lanes, lanes_valid, lane_widths = lanes[:, :, ::stride], lanes_valid[:, :, ::stride], lane_widths[:, :, ::stride]
    a, bb = lanes[:, :, :-1].reshape(b, -1, 2), lanes[:, :, 1:].reshape(b, -1, 2)  # (B, S, 2)
    seg_ok = (lanes_valid[:, :, :-1] & lanes_valid[:, :, 1:]).reshape(b, -1)
    half_w = (0.5 * (lane_widths[:, :, :-1] + lane_widths[:, :, 1:]) / 2).reshape(b, -1)
    reach = max(float(half_w.max()) + cfg.boundary_width, cfg.dist_clip_lane) if half_w.numel() else cfg.dist_clip_lane
    a, bb, seg_ok, half_w = _segments_in_view(
        a, bb, seg_ok, half_w, poses[..., :2], cfg.view_metres / 2 * 2**0.5 + reach
    )
    a = a.reshape(b, 1, 1, -1, 2)
    ab = bb.reshape(b, 1, 1, -1, 2) - a
    d = _segment_distance(pts[:, :, :, None, :] - a, ab)  # (B, K, R², S)
    d = d.masked_fill(~seg_ok.reshape(b, 1, 1, -1), 1e6)
    hw = half_w.reshape(b, 1, 1, -1).expand_as(d)
    drivable = (d <= hw).any(-1)
    near = d.argmin(-1, keepdim=True)
    d_lane = d.gather(-1, near).squeeze(-1)
    boundary = ((d - hw).abs() <= cfg.boundary_width).any(-1) & (d_lane < 1e5)

    # agent boxes: occupancy by the oriented box test, distance to the nearest centre
    centre, psi = agents[..., :2], agents[..., 2]
    rel = world_to_ego_points(
        pts[:, :, :, None, :], torch.cat([centre, psi[..., None]], -1)[:, :, None]
    )  # (B,K,R²,N,2)
    # a pixel is occupied when its cell overlaps the box (half a pixel of slack), so small boxes show
    half_l, half_wd = agents[..., 3][:, :, None] / 2 + m / 2, agents[..., 4][:, :, None] / 2 + m / 2
    inside = (rel[..., 0].abs() <= half_l) & (rel[..., 1].abs() <= half_wd) & agents_valid[:, :, None]
    occupancy = inside.any(-1)
    d_agent = (
        rel.norm(dim=-1).masked_fill(~agents_valid[:, :, None], 1e6).amin(-1)
        if agents.shape[2]
        else torch.full(pts.shape[:3], 1e6, device=pts.device)
    )

    out = torch.stack(
        [
            drivable.float(),
            boundary.float(),
            occupancy.float(),
            (d_lane / cfg.dist_clip_lane).clamp(max=1.0),
            (d_agent / cfg.dist_clip_agent).clamp(max=1.0),
        ],
        2,
    )  # (B, K, 5, R²)
    return out.reshape(b, k, len(GEO_CHANNELS), r, r)


def geometry_targets(batch: Any, cfg: GeoConfig) -> tuple[Tensor, Tensor]:
    """Frames and geometry rasters of the current + T future frames of a SceneBatch.

    Returns ``frames uint8 (B, 1+T, 3, h, w)`` and ``rasters (B, 1+T, 5, R, R)``.
    """
    poses = frame_poses(batch.history, batch.future)
    step = int(round(DT_PLAN / DT_SIM))
    idx = torch.arange(T_PLAN + 1, device=poses.device) * step
    agents = batch.agents[:, idx]
    valid = batch.agents_valid[:, idx]
    frames = torch.cat([batch.image[:, None], batch.future_frames], 1)
    return frames, rasterize_geometry(batch.lanes, batch.lanes_valid, batch.lane_widths, agents, valid, poses, cfg)


# =========================================================================================== semantic
def build_vjepa2(cfg: JEPAConfig) -> nn.Module:
    """A V-JEPA 2 model: the tiny config, or pretrained weights from ``cfg.jepa_model``."""
    from transformers import VJEPA2Config, VJEPA2Model

    if cfg.jepa_model:
        try:
            return VJEPA2Model.from_pretrained(cfg.jepa_model)
        except OSError as e:
            raise FileNotFoundError(
                f"JEPAConfig.jepa_model={cfg.jepa_model!r}: cannot load V-JEPA 2 weights (give a local folder with "
                f"config.json + model.safetensors, or a hub id that is cached locally): {e}"
            ) from e
    vcfg = VJEPA2Config(
        crop_size=cfg.image_size,
        patch_size=cfg.patch_size,
        frames_per_clip=1,
        tubelet_size=1,
        hidden_size=cfg.hidden_size,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        mlp_ratio=2.0,
        pred_hidden_size=cfg.pred_hidden_size,
        pred_num_hidden_layers=cfg.pred_num_layers,
        pred_num_attention_heads=max(1, cfg.pred_hidden_size // 32),
        pred_num_mask_tokens=1,
        num_pooler_layers=1,
    )
    return VJEPA2Model(vcfg)


class JEPATeacher(nn.Module):
    """Student V-JEPA 2 (encoder + predictor) and its EMA target encoder.

    ``features`` (the teacher's output) uses the target encoder: ``(N, n_tok, d_jepa)``.
    """

    def __init__(self, cfg: JEPAConfig):
        super().__init__()
        self.cfg = cfg
        self.model = build_vjepa2(cfg)
        self.target = copy.deepcopy(self.model.encoder).requires_grad_(False)
        vc = self.model.config
        self.image_size = int(vc.crop_size)
        self.tubelet = int(vc.tubelet_size)
        self.dim = int(vc.hidden_size)
        self.n_tok = (self.image_size // int(vc.patch_size)) ** 2

    def _video(self, frames_u8: Tensor) -> Tensor:
        """uint8 (N, 3, h, w) -> (N, tubelet, 3, S, S) clip (a still frame repeated)."""
        x = frames_to_float(frames_u8, self.image_size)
        return x[:, None].expand(-1, self.tubelet, -1, -1, -1)

    @torch.no_grad()
    def features(self, frames_u8: Tensor) -> Tensor:
        """(N, 3, h, w) uint8 -> (N, n_tok, d_jepa), target encoder."""
        return self.target(pixel_values_videos=self._video(frames_u8)).last_hidden_state

    @torch.no_grad()
    def update_target(self) -> None:
        """target <- ema·target + (1-ema)·student."""
        for pt, ps in zip(self.target.parameters(), self.model.encoder.parameters()):
            pt.mul_(self.cfg.ema).add_(ps.detach(), alpha=1 - self.cfg.ema)

    def loss(self, frames_u8: Tensor, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """JEPA objective on ``(N, 3, h, w)`` frames: predict target-encoder features of masked patches."""
        x = self._video(frames_u8)
        n, n_tok = x.shape[0], self.n_tok
        n_tgt = max(1, int(round(self.cfg.mask_ratio * n_tok)))
        perm = torch.rand(n, n_tok, generator=generator).argsort(1).to(x.device)
        tgt_idx, ctx_idx = perm[:, :n_tgt].sort(1).values, perm[:, n_tgt:].sort(1).values
        with torch.no_grad():
            target = self.target(pixel_values_videos=x).last_hidden_state
            target = F.layer_norm(target, target.shape[-1:])
            target = target.gather(1, tgt_idx[..., None].expand(-1, -1, target.shape[-1]))
        enc = self.model.encoder
        h = enc.embeddings(x)
        h = h.gather(1, ctx_idx[..., None].expand(-1, -1, h.shape[-1]))  # the student sees the context only
        for layer in enc.layer:
            h = layer(h, ctx_idx)[0]
        h = enc.layernorm(h)
        full = h.new_zeros(n, n_tok, h.shape[-1]).scatter(1, ctx_idx[..., None].expand_as(h), h)
        pred = self.model.predictor(
            encoder_hidden_states=full, context_mask=[ctx_idx], target_mask=[tgt_idx]
        ).last_hidden_state
        loss = F.smooth_l1_loss(pred, target)
        return {"loss_jepa": loss, "jepa_cos": F.cosine_similarity(pred, target, dim=-1).mean().detach()}


# =========================================================================================== geometric
class _Res(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.GroupNorm(8, c),
            nn.GELU(),
            nn.Conv2d(c, c, 3, padding=1),
            nn.GroupNorm(8, c),
            nn.GELU(),
            nn.Conv2d(c, c, 3, padding=1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(x)


class GeoTeacher(nn.Module):
    """Image -> dense geometry tokens (the features) -> geometry raster (its training head).

    ``features``: ``(N, (S/8)², d_geo)``; ``raster_logits``: ``(N, 5, S/4, S/4)``.
    """

    def __init__(self, cfg: GeoConfig):
        super().__init__()
        self.cfg = cfg
        w, d = cfg.width, cfg.feature_dim
        self.encoder = nn.Sequential(
            nn.Conv2d(3, w, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(w, 2 * w, 3, stride=2, padding=1),
            _Res(2 * w),
            nn.Conv2d(2 * w, d, 3, stride=2, padding=1),
            _Res(d),
        )
        self.norm = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Conv2d(d, d, 3, padding=1), nn.GELU(), nn.Conv2d(d, 4 * len(GEO_CHANNELS), 1))
        self.dim = d
        self.n_tok = (cfg.image_size // 8) ** 2

    def _grid(self, frames_u8: Tensor) -> Tensor:
        return self.encoder(frames_to_float(frames_u8, self.cfg.image_size))  # (N, d, S/8, S/8)

    def features(self, frames_u8: Tensor) -> Tensor:
        """(N, 3, h, w) uint8 -> (N, n_tok, d_geo)."""
        return self.norm(self._grid(frames_u8).flatten(2).transpose(1, 2))

    def raster_logits(self, frames_u8: Tensor) -> Tensor:
        return F.pixel_shuffle(self.head(self._grid(frames_u8)), 2)

    def loss(self, frames_u8: Tensor, rasters: Tensor) -> dict[str, Tensor]:
        """``frames (N, 3, h, w)``, ``rasters (N, 5, R, R)``: BCE on the masks, L1 on the distances."""
        out = self.raster_logits(frames_u8)
        bce = F.binary_cross_entropy_with_logits(out[:, :3], rasters[:, :3])
        l1 = F.l1_loss(torch.sigmoid(out[:, 3:]), rasters[:, 3:])
        with torch.no_grad():
            acc = ((out[:, :3] > 0).float() == rasters[:, :3]).float().mean()
        return {"loss_geo_masks": bce, "loss_geo_dist": l1, "geo_mask_acc": acc}


# =========================================================================================== both
class Teachers(nn.Module):
    """The frozen teachers Stage 2 (and Stage 3's scene context) read.

    ``jepa_tokens(frames (B, F, 3, h, w) uint8) -> (B, F, n_tok_jepa, d_jepa)`` and
    ``geo_tokens(frames) -> (B, F, n_tok_geo, d_geo)``, no gradient, eval mode.
    """

    STAGE = "teachers"

    def __init__(self, cfg: TeachersConfig):
        super().__init__()
        self.cfg = cfg
        self.jepa = JEPATeacher(cfg.jepa)
        self.geo = GeoTeacher(cfg.geo)

    @property
    def d_jepa(self) -> int:
        return self.jepa.dim

    @property
    def d_geo(self) -> int:
        return self.geo.dim

    def loss(
        self, batch: Any, generator: torch.Generator | None = None, rasters: Tensor | None = None
    ) -> dict[str, Tensor]:
        """Training loss of both teachers on a SceneBatch (current + future frames). ``rasters``
        ``(B, 1+T, 5, R, R)`` may be precomputed (:func:`geometry_targets` is the slow part)."""
        self.jepa.update_target()  # EMA of the student after the previous optimiser step
        if rasters is None:
            frames, rasters = geometry_targets(batch, self.cfg.geo)
        else:
            frames = torch.cat([batch.image[:, None], batch.future_frames], 1)
        flat = frames.flatten(0, 1)
        out = {}
        for k, v in self.jepa.loss(flat, generator).items():
            out[k] = v * self.cfg.w_jepa if k.startswith("loss_") else v
        for k, v in self.geo.loss(flat, rasters.flatten(0, 1)).items():
            out[k] = v * self.cfg.w_geo if k.startswith("loss_") else v
        return out

    @staticmethod
    def _per_frame(fn, frames_u8: Tensor) -> Tensor:
        if frames_u8.dim() != 5 or frames_u8.shape[2] != 3:
            raise ValueError(f"Teachers: frames must be (B, F, 3, h, w) uint8, got {tuple(frames_u8.shape)}")
        b, f = frames_u8.shape[:2]
        out = fn(frames_u8.flatten(0, 1))
        return out.reshape(b, f, *out.shape[1:])

    @torch.no_grad()
    def jepa_tokens(self, frames_u8: Tensor) -> Tensor:
        """(B, F, 3, h, w) uint8 -> (B, F, n_tok, d_jepa) target-encoder features."""
        return self._per_frame(self.jepa.features, frames_u8)

    @torch.no_grad()
    def geo_tokens(self, frames_u8: Tensor) -> Tensor:
        """(B, F, 3, h, w) uint8 -> (B, F, n_tok, d_geo) geometry features."""
        return self._per_frame(self.geo.features, frames_u8)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu") -> Teachers:
        """Load frozen teachers from a ``pretrain teachers`` run or checkpoint folder."""
        ckpt = load_checkpoint(find_checkpoint(path), stage=cls.STAGE)
        tcfg = teachers_config_from_dict(ckpt.config.get("teachers", {}), where=str(ckpt.path / "config.json"))
        model = cls(tcfg)
        missing, unexpected = model.load_state_dict(ckpt.state_dict, strict=False)
        if missing or unexpected:
            raise CheckpointError(
                f"{ckpt.path}: teachers weights do not fit the config (missing {missing[:4]}, unexpected "
                f"{unexpected[:4]})"
            )
        return model.to(device).eval().requires_grad_(False)


def teachers_config_from_dict(d: dict, where: str = "config") -> TeachersConfig:
    """Rebuild :class:`TeachersConfig` from its JSON form (unknown keys are an error)."""
    try:
        return TeachersConfig(
            jepa=JEPAConfig(**d.get("jepa", {})),
            geo=GeoConfig(**d.get("geo", {})),
            **{k: v for k, v in d.items() if k not in ("jepa", "geo")},
        )
    except TypeError as e:
        raise CheckpointError(f"{where}: field 'teachers' does not match TeachersConfig: {e}") from e


__all__ = [
    "Teachers",
    "TeachersConfig",
    "JEPAConfig",
    "GeoConfig",
    "pool_tokens",
    "rasterize_geometry",
    "geometry_targets",
    "GEO_CHANNELS",
    "frames_to_float",
]
