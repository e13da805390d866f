"""The DynamicHOI refinement network f_theta(z_n, y, n, cond) -> x0_hat = y + residual (paper Sec. 3.2.1).

Glossary: B batch, T frames, D = 108 state dims (`dhoi_bench.core.state`), W token width, P hand points
(`hand_verts` subsampled MANO vertices + 21 joints), K object keypoints (9 = box corners + centre), A anchors,
C visual feature channels, h x w feature map size, n diffusion step (1..N).

Pipeline (each stage can be switched off in `ModelConfig` for the module ablation):
1. Geometric encoding (`geometric`): the noisy state z_n and the estimate y are decoded to the mesh space: hand
   joints and `hand_verts` vertices via the MANO layer with the clip's betas, object keypoints posed by the object
   pose. All points are camera-frame; each stream's points are fed as its reference point in the camera frame
   (wrist / keypoint centre, x `point_scale` per m) plus the other points relative to it (x `offset_scale` per m),
   a lossless factorisation of the camera-frame points that keeps mm-level finger offsets visible to the MLP. The
   raw state parameters (z and y) are always part of the encoder input; with `geometric=False` they are the only
   input. Separate per-frame MLP encoders (hand, object) give one token per frame per stream, a diffusion-step
   embedding and a sinusoidal temporal encoding are added, and `layers` temporal self-attention layers run per
   stream -> h_geo, o_geo (B, T, W).
2. Visual grounding (`grounding`, Eq. proj_fusion): anchors from y (21 MANO joints; posed object keypoints) are
   projected through K and the per-frame feature map F_t (B, T, C, h, w) (covering the whole W x H image) is
   sampled bilinearly at each of them. An anchor counts as visible when it is in front of the camera and inside
   the image. `grounding_tokens` = "anchor" (default): one token per anchor, LayerNorm then a shared linear map
   C -> `anchor_dim`, zeroed when not visible, followed by the visibility flag; the A tokens of a frame are
   concatenated in anchor order and mapped to W (phi), so the network knows which feature came from which
   anchor (a localising encoder's features at a projected anchor say where the true keypoint lies relative to
   it). With `hand_keypoint_tokens` each hand anchor's token also carries the detected 2D keypoint of that joint
   (`cond.hand_keypoints`, the default encoder's hand-crop stage) minus the anchor's projection, in units of
   `KEYPOINT_SCALE_PX` and clipped to +-`KEYPOINT_CLIP`, zeroed when the anchor is not visible or the keypoint is
   missing (NaN). "mean" (the paper's pooled form, kept as an ablation): the features averaged over the visible anchors (a
   frame with none gets zeros), then LayerNorm + linear C -> W. h_vis = h_geo + phi_h(...), o_vis = o_geo +
   phi_o(...). Skipped when no features are given.
3. Interaction modelling (`interaction`): the 2T tokens [h_vis; o_vis] plus a learned stream embedding and the
   temporal encoding go through `layers` self-attention layers and are split back into T hand and T object tokens.
4. Heads: MLPs g_h (W -> 99) and g_o (W -> 9) regress residuals; x0_hat = y + [g_h, g_o]. The last linear layer of
   each head is zero-initialised, so an untrained network returns y exactly.
5. Temporal output filter (`smooth_window` > 0, our addition): x0_hat = S (y + [g_h, g_o]) with S the fixed (T, T)
   Savitzky-Golay operator (`savgol_matrix`, order 2) over the window's frames, i.e. the residual
   x0_hat - y = S (y + g) - y. Framewise estimates carry white jitter that a free per-frame residual must cancel
   exactly, which an imperfect network does not (its own per-frame errors add jitter: measured on the built-in
   test split, ACCEL rose above the input's); with S the output is smooth by construction and the network learns
   the low-frequency corrections. An untrained network then returns S y, the smoothing baseline.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape
from dhoi_bench.core.hand.mano import KEYPOINT21_FROM_MANO, TIP_IDS, ManoModel, load_mano
from dhoi_bench.core.rotations import rot6d_to_matrix
from dhoi_bench.core.state import HAND_DIM, HAND_ROT6D, HAND_TRANS, OBJ_DIM, OBJ_ROT6D, OBJ_TRANS, STATE_DIM

KEYPOINT_SCALE_PX = 8.0  # [px] unit of the keypoint-minus-anchor token entries
KEYPOINT_CLIP = 4.0  # clip of those entries (+-32 px)

__all__ = ["ModelConfig", "RefineCond", "RefinementNet", "SparseMano", "farthest_point_ids", "project_points"]


@dataclass(frozen=True)
class ModelConfig:
    """Module switches (paper module ablation) and sizes. feature_dim = C of the visual feature maps (384 =
    DINOv2 ViT-S/14); point_scale / offset_scale [1/m] scale the camera-frame reference points and the offsets."""

    geometric: bool = True
    grounding: bool = True
    interaction: bool = True
    width: int = 128
    layers: int = 2
    heads: int = 4
    ff_mult: int = 2
    hand_verts: int = 64
    num_keypoints: int = 9
    feature_dim: int = 384
    dropout: float = 0.0
    point_scale: float = 5.0
    offset_scale: float = 10.0
    smooth_window: int = 0
    grounding_tokens: str = "anchor"
    anchor_dim: int = 16
    hand_keypoint_tokens: bool = False

    def __post_init__(self) -> None:
        if self.hand_keypoint_tokens and not (self.grounding and self.grounding_tokens == "anchor"):
            raise ValidationError("ModelConfig.hand_keypoint_tokens needs grounding=True and grounding_tokens="
                                  "'anchor' (the keypoints ride on the per-anchor hand tokens)")
        if self.grounding_tokens not in ("anchor", "mean"):
            raise ValidationError(f"ModelConfig.grounding_tokens: got {self.grounding_tokens!r}, expected 'anchor' "
                                  "(one token per anchor) or 'mean' (features averaged over the anchors)")
        for name in ("width", "layers", "heads", "ff_mult", "hand_verts", "num_keypoints", "feature_dim",
                     "anchor_dim"):
            if getattr(self, name) < 1:
                raise ValidationError(f"ModelConfig.{name}: got {getattr(self, name)}, expected >= 1")
        if self.width % self.heads:
            raise ValidationError(f"ModelConfig: width {self.width} is not divisible by heads {self.heads}")
        if self.smooth_window < 0 or (self.smooth_window and self.smooth_window % 2 == 0):
            raise ValidationError(f"ModelConfig.smooth_window: got {self.smooth_window}, expected 0 (off) or odd > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValidationError(f"ModelConfig.dropout: got {self.dropout}, expected in [0, 1)")


@dataclass
class RefineCond:
    """Per-batch conditioning. betas (B, 10); obj_keypoints (B, K, 3) [m] canonical object keypoints; is_left (B,)
    bool or None (all right hands); K (B, 3, 3) intrinsics [px] (needed for grounding); features (B, T, C, h, w)
    or None; image_size (B, 2) = (width, height) [px] of the images the feature maps cover; hand_keypoints
    (B, T, 21, 2) [px] detected 2D hand keypoints (common 21-joint order; NaN where missing) or None."""

    betas: torch.Tensor
    obj_keypoints: torch.Tensor
    is_left: torch.Tensor | None = None
    K: torch.Tensor | None = None
    features: torch.Tensor | None = None
    image_size: torch.Tensor | None = None
    hand_keypoints: torch.Tensor | None = None

    def to(self, device) -> "RefineCond":
        mv = lambda v: None if v is None else v.to(device)  # noqa: E731
        return RefineCond(mv(self.betas), mv(self.obj_keypoints), mv(self.is_left), mv(self.K), mv(self.features),
                          mv(self.image_size), mv(self.hand_keypoints))


def farthest_point_ids(points: np.ndarray, k: int) -> np.ndarray:
    """(k,) indices of a deterministic farthest-point subsample of points (V, 3), starting at index 0."""
    if not 1 <= k <= len(points):
        raise ValidationError(f"farthest_point_ids: k = {k}, expected 1..{len(points)}")
    ids = [0]
    d = np.linalg.norm(points - points[0], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        ids.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.asarray(ids, dtype=np.int64)


def project_points(p: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection. p (B, T, A, 3) camera-frame [m], K (B, 3, 3) -> uv (B, T, A, 2) [px], depth (B, T, A)."""
    z = p[..., 2]
    zs = torch.where(z.abs() < 1e-6, torch.full_like(z, 1e-6), z)
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    s = K[:, 0, 1, None, None]
    u = fx * p[..., 0] / zs + s * p[..., 1] / zs + cx
    v = fy * p[..., 1] / zs + cy
    return torch.stack([u, v], dim=-1), z


class SparseMano(nn.Module):
    """MANO skinning of a vertex subset only (same maths as `dhoi_bench.core.hand.mano.lbs`, tested against
    `ManoLayer.forward_rotmats`): the 16 joints need only J(betas) = J_regressor (v_template + shapedirs betas),
    which is precomputed as a (16, 3) template and (16, 3, 10) shape basis, so the per-frame cost is the
    kinematic chain plus skinning of the S selected vertices (S = len(vert_ids) + 5 fingertips) instead of 778.

    forward(rotmats (N, 16, 3, 3), betas (N, 10), trans (N, 3)) -> (verts (N, len(vert_ids), 3), joints (N, 21, 3)
    in the common 21-keypoint order), [m].
    """

    def __init__(self, model: ManoModel, vert_ids: np.ndarray, tip_convention: str = "manopth") -> None:
        super().__init__()
        self.parents = tuple(int(p) for p in model.parents)
        self.num_sel = len(vert_ids)
        ids = np.concatenate([np.asarray(vert_ids, dtype=np.int64), np.asarray(TIP_IDS[tip_convention])])
        f64 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
        Jr = np.asarray(model.J_regressor, dtype=np.float64)
        bufs = {
            "J_template": Jr @ model.v_template,  # (16, 3)
            "J_shapedirs": np.einsum("jv,vck->jck", Jr, model.shapedirs),  # (16, 3, 10)
            "v_template": model.v_template[ids], "shapedirs": model.shapedirs[ids],
            "posedirs": model.posedirs[ids], "weights": model.weights[ids],
        }
        for name, value in bufs.items():
            self.register_buffer(name, f64(value).float(), persistent=False)
        self.register_buffer("keypoint_order", torch.as_tensor(KEYPOINT21_FROM_MANO), persistent=False)

    def forward(self, rotmats: torch.Tensor, betas: torch.Tensor, trans: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        dt = rotmats.dtype
        b = lambda name: getattr(self, name).to(dt)  # noqa: E731
        betas = betas.to(dt)
        J = b("J_template") + torch.einsum("jck,nk->njc", b("J_shapedirs"), betas)  # (N, 16, 3)
        v = b("v_template") + torch.einsum("sck,nk->nsc", b("shapedirs"), betas)  # (N, S, 3)
        eye = torch.eye(3, dtype=dt, device=rotmats.device)
        pose_feature = (rotmats[:, 1:] - eye).flatten(1)  # (N, 135)
        v = v + torch.einsum("scp,np->nsc", b("posedirs"), pose_feature)
        G = [rotmats[:, 0]]
        p = [J[:, 0]]
        for j in range(1, 16):
            q = self.parents[j]
            G.append(G[q] @ rotmats[:, j])
            p.append(p[q] + (G[q] @ (J[:, j] - J[:, q])[..., None])[..., 0])
        Gs, ps = torch.stack(G, 1), torch.stack(p, 1)  # (N, 16, 3, 3), (N, 16, 3)
        t = ps - (Gs @ J[..., None])[..., 0]  # (N, 16, 3) skinning translation
        w = b("weights")  # (S, 16)
        Rv = torch.einsum("sj,njcd->nscd", w, Gs)  # (N, S, 3, 3)
        verts = (Rv @ v[..., None])[..., 0] + torch.einsum("sj,njc->nsc", w, t) + trans[:, None]
        joints16 = ps + trans[:, None]
        joints = torch.cat([joints16, verts[:, self.num_sel:]], dim=1)[:, self.keypoint_order]
        return verts[:, :self.num_sel], joints


@functools.lru_cache(maxsize=32)
def savgol_matrix(T: int, window: int, order: int = 2) -> torch.Tensor:
    """(T, T) float64 matrix S with S @ x = scipy `savgol_filter(x, w, order, axis=0, mode="interp")`, w = the
    largest odd number <= min(window, T); the identity when w <= order."""
    from scipy.signal import savgol_filter

    w = min(window, T if T % 2 else T - 1)
    if w <= order:
        return torch.eye(T, dtype=torch.float64)
    return torch.as_tensor(savgol_filter(np.eye(T), w, order, axis=0, mode="interp"))


def sinusoid(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of positions x (...) -> (..., dim)."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    ang = x.float()[..., None] * freq
    emb = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)
    return emb if dim % 2 == 0 else torch.cat([emb, torch.zeros_like(emb[..., :1])], dim=-1)


def _mlp(d_in: int, width: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, width), nn.LayerNorm(width), nn.GELU(), nn.Linear(width, d_out))


def _encoder(cfg: ModelConfig) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, cfg.ff_mult * cfg.width, cfg.dropout, activation="gelu",
                                       batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, cfg.layers, norm=nn.LayerNorm(cfg.width), enable_nested_tensor=False)


class RefinementNet(nn.Module):
    """f_theta. `forward(z (B, T, 108), y (B, T, 108), n (B,) long, cond: RefineCond) -> x0_hat (B, T, 108)`."""

    def __init__(self, cfg: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        W = cfg.width
        right = load_mano(None, "right")
        vert_ids = farthest_point_ids(right.v_template, cfg.hand_verts)
        self.mano_right = SparseMano(right, vert_ids)
        self.mano_left = SparseMano(load_mano(None, "left"), vert_ids)
        P, Kp = cfg.hand_verts + 21, cfg.num_keypoints
        hand_in, obj_in = 2 * HAND_DIM, 2 * OBJ_DIM
        if cfg.geometric:
            hand_in += 2 * (3 + 3 * P)  # z and y: reference point + P offsets
            obj_in += 2 * (3 + 3 * Kp)
        self.hand_enc = _mlp(hand_in, W, W)
        self.obj_enc = _mlp(obj_in, W, W)
        self.step_mlp = nn.Sequential(nn.Linear(W, W), nn.GELU(), nn.Linear(W, W))
        self.hand_temporal = _encoder(cfg)
        self.obj_temporal = _encoder(cfg)
        if cfg.grounding and cfg.grounding_tokens == "mean":
            self.phi_h = nn.Sequential(nn.LayerNorm(cfg.feature_dim), nn.Linear(cfg.feature_dim, W))
            self.phi_o = nn.Sequential(nn.LayerNorm(cfg.feature_dim), nn.Linear(cfg.feature_dim, W))
        elif cfg.grounding:
            C, d = cfg.feature_dim, cfg.anchor_dim
            self.token_h = nn.Sequential(nn.LayerNorm(C), nn.Linear(C, d))
            self.token_o = nn.Sequential(nn.LayerNorm(C), nn.Linear(C, d))
            self.phi_h = nn.Linear(21 * (d + 1 + 2 * cfg.hand_keypoint_tokens), W)
            self.phi_o = nn.Linear(Kp * (d + 1), W)
        if cfg.interaction:
            self.stream_emb = nn.Parameter(torch.zeros(2, W))
            nn.init.normal_(self.stream_emb, std=0.02)
            self.interaction = _encoder(cfg)
        self.head_h = _mlp(W, W, HAND_DIM)
        self.head_o = _mlp(W, W, OBJ_DIM)
        for head in (self.head_h, self.head_o):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)

    # ------------------------------------------------------------------------------------------- geometry
    def decode_hand(self, x: torch.Tensor, betas: torch.Tensor, is_left: torch.Tensor | None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """State (B, T, 108) -> (subsampled vertices (B, T, hand_verts, 3), joints (B, T, 21, 3)) camera frame [m]."""
        B, T = x.shape[:2]
        R = rot6d_to_matrix(x[..., HAND_ROT6D].reshape(B, T, 16, 6))  # (B, T, 16, 3, 3)
        trans = x[..., HAND_TRANS]
        bt = betas[:, None, :].expand(B, T, 10).to(x.dtype)
        verts = x.new_empty(B, T, self.cfg.hand_verts, 3)
        joints = x.new_empty(B, T, 21, 3)
        left = torch.zeros(B, dtype=torch.bool, device=x.device) if is_left is None else is_left.bool()
        for layer, sel in ((self.mano_right, ~left), (self.mano_left, left)):
            if bool(sel.any()):
                v, j = layer(R[sel].flatten(0, 1), bt[sel].flatten(0, 1), trans[sel].flatten(0, 1))
                verts[sel] = v.unflatten(0, (-1, T))
                joints[sel] = j.unflatten(0, (-1, T))
        return verts, joints

    @staticmethod
    def pose_keypoints(x: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
        """State (B, T, 108), canonical keypoints (B, K, 3) -> posed keypoints (B, T, K, 3) camera frame [m]."""
        R = rot6d_to_matrix(x[..., OBJ_ROT6D])  # (B, T, 3, 3)
        return torch.einsum("btij,bkj->btki", R, keypoints.to(x.dtype)) + x[..., None, OBJ_TRANS]

    def _point_features(self, pts: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """pts (B, T, P, 3), ref (B, T, 3) -> (B, T, 3 + 3 P): [ref * point_scale, (pts - ref) * offset_scale]."""
        rel = (pts - ref[..., None, :]) * self.cfg.offset_scale
        return torch.cat([ref * self.cfg.point_scale, rel.flatten(-2)], dim=-1)

    def _hand_points(self, x, cond):
        verts, joints = self.decode_hand(x, cond.betas, cond.is_left)
        return torch.cat([joints, verts], dim=-2), joints  # (B, T, P, 3) with the wrist first

    # ------------------------------------------------------------------------------------------- grounding
    @staticmethod
    def _sample(feats: torch.Tensor, anchors: torch.Tensor, K: torch.Tensor, size: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """feats (B, T, C, h, w), anchors (B, T, A, 3), K (B, 3, 3), size (B, 2) -> (features at the projected
        anchors (B, T, A, C), visible (B, T, A) bool, projections (B, T, A, 2) [px])."""
        B, T, C, h, w = feats.shape
        uv, depth = project_points(anchors, K)
        wh = size.to(uv.dtype)[:, None, None, :]
        grid = 2.0 * (uv + 0.5) / wh - 1.0  # align_corners=False: -1 / 1 are the image's outer edges
        vis = (depth > 1e-3) & (grid.abs() <= 1.0).all(-1)  # (B, T, A)
        sampled = nn.functional.grid_sample(feats.reshape(B * T, C, h, w), grid.reshape(B * T, 1, -1, 2).to(feats.dtype),
                                            mode="bilinear", padding_mode="zeros", align_corners=False)
        return sampled.reshape(B, T, C, -1).transpose(-1, -2), vis, uv

    def _ground(self, feats: torch.Tensor, anchors: torch.Tensor, K: torch.Tensor, size: torch.Tensor,
                stream: str, keypoints: torch.Tensor | None = None) -> torch.Tensor:
        """Eq. proj_fusion for stream "h" or "o" -> (B, T, W) (module docstring, stage 2); `keypoints`
        (B, T, A, 2) [px] the detected 2D keypoints of the anchors (hand stream with `hand_keypoint_tokens`)."""
        sampled, vis, uv = self._sample(feats, anchors, K, size)
        m = vis.to(sampled.dtype)[..., None]  # (B, T, A, 1)
        phi = self.phi_h if stream == "h" else self.phi_o
        if self.cfg.grounding_tokens == "mean":
            return phi((sampled * m).sum(-2) / m.sum(-2).clamp(min=1.0))
        tokens = (self.token_h if stream == "h" else self.token_o)(sampled) * m  # (B, T, A, anchor_dim)
        parts = [tokens, m]
        if keypoints is not None:
            delta = ((keypoints.to(uv.dtype) - uv) / KEYPOINT_SCALE_PX).clamp(-KEYPOINT_CLIP, KEYPOINT_CLIP)
            parts.append(torch.nan_to_num(delta, nan=0.0) * m.to(delta.dtype))
        return phi(torch.cat([q.to(sampled.dtype) for q in parts], dim=-1).flatten(-2))

    # ------------------------------------------------------------------------------------------- forward
    def forward(self, z: torch.Tensor, y: torch.Tensor, n: torch.Tensor, cond: RefineCond) -> torch.Tensor:
        if z.ndim != 3 or z.shape[-1] != STATE_DIM or z.shape != y.shape:
            raise ShapeError(f"RefinementNet: z {tuple(z.shape)} and y {tuple(y.shape)}, expected both (B, T, "
                             f"{STATE_DIM})")
        B, T, _ = z.shape
        check_shape("cond.betas", cond.betas.shape, (10,))
        check_shape("cond.obj_keypoints", cond.obj_keypoints.shape, (self.cfg.num_keypoints, 3))
        cfg = self.cfg
        hand_in = [z[..., :HAND_DIM], y[..., :HAND_DIM]]
        obj_in = [z[..., HAND_DIM:], y[..., HAND_DIM:]]
        need_y_geo = cfg.geometric or (cfg.grounding and cond.features is not None)
        if need_y_geo:
            zy = torch.cat([z, y], dim=0)
            c2 = RefineCond(cond.betas.repeat(2, 1), cond.obj_keypoints.repeat(2, 1, 1),
                            None if cond.is_left is None else cond.is_left.repeat(2))
            pts, joints = self._hand_points(zy, c2)
            kps = self.pose_keypoints(zy, c2.obj_keypoints)
            if cfg.geometric:
                hp = self._point_features(pts, joints[..., 0, :])
                op = self._point_features(kps, kps.mean(-2))
                hand_in += [hp[:B], hp[B:]]
                obj_in += [op[:B], op[B:]]
        h = self.hand_enc(torch.cat(hand_in, dim=-1))  # (B, T, W)
        o = self.obj_enc(torch.cat(obj_in, dim=-1))
        pos = sinusoid(torch.arange(T, device=z.device), cfg.width).to(h.dtype)  # (T, W)
        step = self.step_mlp(sinusoid(n.reshape(-1).to(z.device), cfg.width).to(h.dtype)).expand(B, -1)  # (B, W)
        h = self.hand_temporal(h + pos + step[:, None])
        o = self.obj_temporal(o + pos + step[:, None])
        if cfg.grounding and cond.features is not None:
            if cond.K is None or cond.image_size is None:
                raise ValidationError("RefinementNet: visual grounding needs cond.K and cond.image_size")
            f = cond.features
            if f.ndim != 5 or f.shape[:2] != (B, T) or f.shape[2] != cfg.feature_dim:
                raise ShapeError(f"cond.features: got {tuple(f.shape)}, expected ({B}, {T}, {cfg.feature_dim}, h, w)")
            kp = None
            if cfg.hand_keypoint_tokens:
                kp = cond.hand_keypoints
                if kp is None:
                    raise ValidationError("RefinementNet: this model reads detected 2D hand keypoints "
                                          "(hand_keypoint_tokens); give cond.hand_keypoints (`dhoi-bench data "
                                          "features` caches them beside the features)")
                if kp.shape != (B, T, 21, 2):
                    raise ShapeError(f"cond.hand_keypoints: got {tuple(kp.shape)}, expected ({B}, {T}, 21, 2)")
            h = h + self._ground(f.to(h.dtype), joints[B:], cond.K, cond.image_size, "h", kp)
            o = o + self._ground(f.to(h.dtype), kps[B:], cond.K, cond.image_size, "o")
        if cfg.interaction:
            tokens = torch.cat([h + self.stream_emb[0] + pos, o + self.stream_emb[1] + pos], dim=1)  # (B, 2T, W)
            tokens = self.interaction(tokens)
            h, o = tokens[:, :T], tokens[:, T:]
        residual = torch.cat([self.head_h(h), self.head_o(o)], dim=-1)
        out = y + residual.to(y.dtype)
        if cfg.smooth_window:
            out = torch.einsum("ts,bsd->btd", savgol_matrix(T, cfg.smooth_window).to(out), out)
        return out
