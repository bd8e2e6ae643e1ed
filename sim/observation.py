"""The paper's factored state: one 14 × 18 × 18 image per object, built from batch renders.

For every object slot ``k`` of every world (Appendix A of the paper):

1. **Box.** The smallest rectangle around the object's mask in each side view (``side_right``,
   ``side_left``), grown by 4 px on every side and then, if still smaller, grown symmetrically
   to at least 18 × 18 px. A box that would leave the image is *shifted* inward (its size is
   kept); only a box larger than the image is clipped to it. The mask comes from the renderer's
   per-pixel geom ids (``box_source='segmentation'``, simulation) or from HSV colour
   segmentation of uniquely coloured blocks (``box_source='hsv'``, the real-camera path).
2. **Crop.** The RGB image (floats in [0, 1]) and four full-image coordinate grids — x and y in
   [−1, 1] (left → right, top → bottom) and their mirrors (right → left, bottom → top) — are
   cropped to the box and resized to 18 × 18 with bilinear sampling (pixel-centre aligned, the
   same mapping as ``cv2.resize(..., INTER_LINEAR)``): 3 + 4 = 7 channels per view.
3. **Views.** The two views are concatenated channel-wise: 14 × 18 × 18 per object,
   ``images`` of shape (nworld, nobj, 14, 18, 18), channel order
   ``[R, G, B, x, y, x_mirror, y_mirror]`` of view 0, then the same for view 1.

Special cases, all flagged in :class:`FactoredState`:

* **In hand** (``env.held``): the object's two views are taken from the gripper cameras
  (``hand_front``, ``hand_side``) instead, cropped around its mask there, with all four
  coordinate-grid channels set to zero (as in the paper). ``in_hand[w, k]`` is True.
* **Occluded**: an object with no visible pixel in a view gets an all-zero crop for that view
  (RGB and grids), an all-zero box, and ``visible[w, k, view] = False``. The other view is
  unaffected. (With the paper's 4 px padding this only happens for full occlusion.)
* **Left the workspace**: an object whose centre lies more than 2 cm outside the 30 × 30 cm
  workspace in x or y, or below the table top, gets ``in_workspace[w, k] = False`` and is
  otherwise treated normally (cropped wherever it is visible, zero where it is not). A held
  object always counts as in the workspace (the arm carries it home, outside the box).

Object identity is the slot order ``k`` of the environment (``env.index.obj_geom[k]``, colour
``DISTINCT_COLORS[k]``), so it is consistent within and across episodes.

Everything is batched in torch on the env's device: boxes for all worlds, cameras and objects at
once (a loop over the handful of objects builds the masks), and all crops in two
``grid_sample`` calls. Only :func:`hsv_boxes` calls OpenCV (one ``cvtColor`` over the whole
stacked batch).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from sim.blocks import WORKSPACE_X, WORKSPACE_Y

if TYPE_CHECKING:
    from sim.env import BatchedEnv
    from sim.render import BatchRenderer

SIDE_VIEWS = (0, 1)
"""Camera indices (in :class:`sim.render.BatchRenderer` order) of the two side views."""
HAND_VIEWS = (2, 3)
"""Camera indices of the two gripper views (``hand_front``, ``hand_side``)."""
CHANNELS_PER_VIEW = 7
"""3 RGB + 4 coordinate grids."""
BOX_SOURCES = ("segmentation", "hsv")


@dataclass
class ObservationConfig:
    """How the factored state is cut out of the renders."""

    crop_size: int = 18
    """Side of each resized crop [px]."""
    padding: int = 4
    """Symmetric padding added to the mask's bounding box on every side [px]."""
    min_box: int = 18
    """Boxes smaller than this (after padding) are grown symmetrically to this size [px]."""
    box_source: str = "segmentation"
    """'segmentation' (renderer geom ids) or 'hsv' (colour segmentation, needs
    ``EnvConfig(colors='distinct')``); :meth:`FactoredObserver.observe` may override it."""
    workspace_margin: float = 0.02
    """An object centre further than this outside the workspace is flagged [m]."""
    min_height: float = 0.0
    """An object centre below this height (the table top) is flagged as fallen [m]."""
    hsv_hue_tol: float = 8.0
    """HSV: largest hue difference to a block's colour, OpenCV units (0–180)."""
    hsv_sat_scale: float = 30.0
    """HSV: saturation difference (0–255) weighted like ``hsv_hue_tol`` of hue when choosing
    the nearest block colour. Diffuse shading scales RGB, so a face keeps its colour's hue and
    saturation; saturation separates the orange and brown blocks, whose hues are 2 units apart.
    It is no acceptance limit: specular highlights lower saturation."""
    hsv_min_saturation: int = 120
    """HSV: less saturated pixels (table, robot, sky-blue background at 80) are ignored."""
    hsv_min_value: int = 30
    """HSV: darker pixels (value below this, 0–255) are ignored (unreliable hue)."""
    hsv_min_pixels: int = 1
    """HSV: fewer matching pixels than this count as not visible (raise for noisy cameras)."""


def default_config() -> ObservationConfig:
    """The paper's settings: 4 px padding, 18 × 18 px minimum box, 18 × 18 crops."""
    return ObservationConfig()


@dataclass
class FactoredState:
    """The factored observation of a batch of worlds (all tensors on the env's device)."""

    images: torch.Tensor
    """(nworld, nobj, 14, S, S) float32: per view ``[R, G, B, x, y, x_mirror, y_mirror]``, the
    two views concatenated; zero for an occluded view; grids zero for an object in hand."""
    boxes: torch.Tensor
    """(nworld, nobj, 2, 4) int64 crop boxes ``(x0, y0, x1, y1)``, exclusive end, in pixels of
    the camera in ``cameras``; all zero where not visible."""
    mask_boxes: torch.Tensor
    """(nworld, nobj, 2, 4) int64 tight boxes of the masks (before padding), same conventions."""
    visible: torch.Tensor
    """(nworld, nobj, 2) bool: the object has at least one pixel in that view."""
    in_hand: torch.Tensor
    """(nworld, nobj) bool: held by the gripper; its views come from the hand cameras."""
    in_workspace: torch.Tensor
    """(nworld, nobj) bool: centre within the workspace (+ margin) and above the table, or held."""
    cameras: torch.Tensor
    """(nworld, nobj, 2) int64: renderer camera index each view was cropped from (0, 1 side;
    2, 3 hand)."""


# ---------------------------------------------------------------------------- pure functions
def coordinate_grids(image_size: int | tuple[int, int], device: torch.device | str | None = None,
                     ) -> torch.Tensor:
    """The four full-image coordinate grids, (4, H, W) float32.

    Channel 0: x from −1 (left pixel centre) to +1 (right); 1: y from −1 (top) to +1 (bottom);
    2 and 3: their mirrors (right → left, bottom → top). Cropping these with the same box as the
    RGB image tells the model where in the image the crop was taken.
    """
    h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
    xs = torch.linspace(-1.0, 1.0, w, device=device)
    ys = torch.linspace(-1.0, 1.0, h, device=device)
    gx = xs[None, :].expand(h, w)
    gy = ys[:, None].expand(h, w)
    return torch.stack([gx, gy, gx.flip(-1), gy.flip(-2)]).contiguous()


def mask_boxes(masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Smallest boxes around boolean masks (..., H, W).

    Returns ``boxes`` (..., 4) int64 ``(x0, y0, x1, y1)`` with exclusive ends, and ``visible``
    (...) bool (any pixel set). Empty masks give an all-zero box.
    """
    h, w = masks.shape[-2:]
    cols = masks.any(dim=-2).to(torch.uint8)
    rows = masks.any(dim=-1).to(torch.uint8)
    visible = rows.amax(dim=-1).bool()
    x0 = cols.argmax(dim=-1)
    x1 = w - cols.flip(-1).argmax(dim=-1)
    y0 = rows.argmax(dim=-1)
    y1 = h - rows.flip(-1).argmax(dim=-1)
    boxes = torch.stack([x0, y0, x1, y1], dim=-1).long()
    return boxes * visible[..., None], visible


def padded_boxes(mask_boxes: torch.Tensor, pad: int, min_size: int,
                 image_size: int | tuple[int, int]) -> torch.Tensor:
    """Crop boxes from tight mask boxes (..., 4) ``(x0, y0, x1, y1)``, exclusive ends.

    Adds ``pad`` px on every side, then grows each axis symmetrically to at least ``min_size``
    (an odd deficit puts the extra pixel on the right/bottom), then shifts a box that leaves the
    image back inside without changing its size; a box larger than the image is clipped to it.
    ``image_size`` is ``H == W`` or ``(H, W)``. Returns int64 boxes of the same shape.
    """
    h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
    b = mask_boxes.long()
    out = []
    for lo, hi, size in ((b[..., 0], b[..., 2], w), (b[..., 1], b[..., 3], h)):
        lo, hi = lo - pad, hi + pad
        deficit = (min_size - (hi - lo)).clamp(min=0)
        lo = lo - deficit // 2
        hi = hi + (deficit - deficit // 2)
        shift = (-lo).clamp(min=0) - (hi - size).clamp(min=0)
        lo = (lo + shift).clamp(min=0)
        hi = (hi + shift).clamp(max=size)
        out.append((lo, hi))
    (x0, x1), (y0, y1) = out
    return torch.stack([x0, y0, x1, y1], dim=-1)


def crop_and_resize(images: torch.Tensor, boxes: torch.Tensor, out_size: int,
                    source: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinear crops of many boxes per image, resized to ``out_size`` × ``out_size``.

    ``images`` (N, C, H, W) float, or a stack (N, D, C, H, W) from which each box picks image
    ``source[n, k]`` (N, K) long. ``boxes`` (N, K, 4) ``(x0, y0, x1, y1)`` in pixels, exclusive
    ends (pixel i covers [i, i + 1)). Output pixel j samples the input at pixel-centre coordinate
    ``x0 + (j + 0.5) (x1 − x0) / out_size − 0.5`` (``cv2.resize`` INTER_LINEAR / ``roi_align``
    with ``aligned=True`` and one sample per bin), so a box of exactly ``out_size`` px is copied
    exactly. Samples beyond the image repeat its border. Returns (N, K, C, out_size, out_size).
    All crops are taken in one ``grid_sample`` call.
    """
    if images.dim() == 4:
        images = images[:, None]
        source = None
    n, d, c, h, w = images.shape
    k = boxes.shape[1]
    s = out_size
    b = boxes.to(images.dtype)
    t = (torch.arange(s, device=images.device, dtype=images.dtype) + 0.5) / s
    # Normalised coordinates for align_corners=False: pixel-edge coordinate u -> 2 u / W - 1.
    gx = (b[..., 0, None] + t * (b[..., 2] - b[..., 0])[..., None]) * (2.0 / w) - 1.0  # (N,K,S)
    gy = (b[..., 1, None] + t * (b[..., 3] - b[..., 1])[..., None]) * (2.0 / h) - 1.0
    if source is None:
        gz = torch.full((n, k), -1.0 + 1.0 / d, device=images.device, dtype=images.dtype)
    else:
        # Depth slice i sits exactly at normalised (2 i + 1) / D − 1: no mixing between slices.
        gz = (2.0 * source.to(images.dtype) + 1.0) / d - 1.0
    grid = torch.stack([
        gx[:, :, None, :].expand(n, k, s, s),
        gy[:, :, :, None].expand(n, k, s, s),
        gz[:, :, None, None].expand(n, k, s, s),
    ], dim=-1)  # (N, K, S, S, 3), one "depth" row of the output grid per box
    vol = images.permute(0, 2, 1, 3, 4)  # (N, C, D, H, W)
    out = F.grid_sample(vol, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out.permute(0, 2, 1, 3, 4)  # (N, K, C, S, S)


def workspace_flags(centers: torch.Tensor, margin: float = 0.02, min_height: float = 0.0,
                    ) -> torch.Tensor:
    """True where an object centre (..., 3) lies within the workspace grown by ``margin`` [m]
    in x and y and not below ``min_height`` (the table top)."""
    x, y, z = centers[..., 0], centers[..., 1], centers[..., 2]
    return ((x >= WORKSPACE_X[0] - margin) & (x <= WORKSPACE_X[1] + margin)
            & (y >= WORKSPACE_Y[0] - margin) & (y <= WORKSPACE_Y[1] + margin)
            & (z >= min_height))


def segmentation_boxes(seg: torch.Tensor, geom_ids: Sequence[int]) -> tuple[torch.Tensor,
                                                                             torch.Tensor]:
    """Tight boxes of each object in renderer segmentation ``seg`` (..., H, W) of geom ids.

    Returns ``boxes`` (..., nobj, 4) int64 and ``visible`` (..., nobj) bool, object ``k`` being
    geom ``geom_ids[k]``.
    """
    out = [mask_boxes(seg == int(g)) for g in geom_ids]
    return torch.stack([o[0] for o in out], dim=-2), torch.stack([o[1] for o in out], dim=-1)


def _reference_hs(colors: Sequence[Sequence[float]]) -> np.ndarray:
    rgb = np.array([[c[:3] for c in colors]], dtype=np.float64)
    rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(rgb8, cv2.COLOR_RGB2HSV)[0, :, :2].astype(np.float32)


def hsv_boxes(rgb: torch.Tensor | np.ndarray, colors: Sequence[Sequence[float]],
              hue_tol: float = 8.0, sat_scale: float = 30.0, min_saturation: int = 120,
              min_value: int = 30, min_pixels: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes of uniquely coloured blocks by colour segmentation in HSV (the real-camera path).

    ``rgb`` (..., H, W, 3) uint8 (torch or numpy, any batch shape); ``colors`` one RGB(A) float
    colour in [0, 1] per object (e.g. ``sim.scene.DISTINCT_COLORS[:nobj]``). Each pixel is
    converted to HSV with OpenCV and assigned to the colour nearest in (hue, saturation) — hue
    circular, differences scaled by ``hue_tol`` and ``sat_scale`` — if its hue is within
    ``hue_tol`` of that colour's, its saturation at least ``min_saturation`` and its value at
    least ``min_value``. Returns ``boxes`` (..., ncolor, 4)
    int64 ``(x0, y0, x1, y1)`` exclusive and ``visible`` (..., ncolor) bool (at least
    ``min_pixels`` pixels), in the format of :func:`segmentation_boxes`, on ``rgb``'s device.
    """
    device = rgb.device if isinstance(rgb, torch.Tensor) else torch.device("cpu")
    arr = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if arr.dtype != np.uint8 or arr.shape[-1] != 3 or arr.ndim < 3:
        raise ValueError(f"rgb must be uint8 (..., H, W, 3), got {arr.dtype} {arr.shape}")
    batch, (h, w) = arr.shape[:-3], arr.shape[-3:-1]
    # One cvtColor call for the whole batch: images stacked vertically (the conversion is
    # per pixel, so this equals converting each image).
    hsv = cv2.cvtColor(np.ascontiguousarray(arr.reshape(-1, w, 3)), cv2.COLOR_RGB2HSV)
    hsv = torch.from_numpy(hsv.reshape(*batch, h, w, 3)).to(torch.float32)
    ref = torch.from_numpy(_reference_hs(colors))  # (ncolor, 2)
    dh = (hsv[..., None, 0] - ref[:, 0]).abs()
    dh = torch.minimum(dh, 180.0 - dh)
    ds = hsv[..., None, 1] - ref[:, 1]
    dist = (dh / hue_tol) ** 2 + (ds / sat_scale) ** 2  # (..., H, W, ncolor)
    label = dist.argmin(dim=-1)
    valid = ((torch.gather(dh, -1, label[..., None])[..., 0] <= hue_tol)
             & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= min_value))
    label = torch.where(valid, label, torch.full_like(label, -1))
    boxes, visible = [], []
    for k in range(len(colors)):
        mask = label == k
        b, _ = mask_boxes(mask)
        vis = mask.flatten(-2).sum(-1) >= max(min_pixels, 1)
        boxes.append(b * vis[..., None])
        visible.append(vis)
    return torch.stack(boxes, dim=-2).to(device), torch.stack(visible, dim=-1).to(device)


def factor_views(rgb: torch.Tensor, obj_boxes: torch.Tensor, obj_visible: torch.Tensor,
                 in_hand: torch.Tensor, config: ObservationConfig | None = None,
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Assemble the factored images from renders and per-camera tight object boxes.

    ``rgb`` (nworld, 4, H, W, 3) uint8 in renderer camera order (side_right, side_left,
    hand_front, hand_side); ``obj_boxes`` (nworld, 4, nobj, 4) tight mask boxes and
    ``obj_visible`` (nworld, 4, nobj) per camera (from :func:`segmentation_boxes` or
    :func:`hsv_boxes`); ``in_hand`` (nworld, nobj) bool. View ``v`` of object ``k`` comes from
    side camera ``v``, or from hand camera ``v`` (with zero grids) if the object is in hand.

    Returns ``images`` (nworld, nobj, 14, S, S) float32, crop ``boxes`` (nworld, nobj, 2, 4),
    tight ``mask_boxes`` (nworld, nobj, 2, 4), ``visible`` (nworld, nobj, 2) and ``cameras``
    (nworld, nobj, 2) — see :class:`FactoredState`.
    """
    cfg = config or default_config()
    nw, ncam, h, w, _ = rgb.shape
    if ncam != 4:
        raise ValueError(f"need the 2 side + 2 hand cameras (ncam=4), got ncam={ncam}")
    nobj = obj_boxes.shape[2]
    dev = rgb.device
    held = in_hand.to(device=dev, dtype=torch.bool)
    views = torch.arange(2, device=dev)
    cameras = views + 2 * held[..., None].long()  # (W, K, 2)
    per_obj_boxes = obj_boxes.to(dev).long().permute(0, 2, 1, 3)  # (W, K, ncam, 4)
    mboxes = torch.gather(per_obj_boxes, 2, cameras[..., None].expand(nw, nobj, 2, 4))
    visible = torch.gather(obj_visible.to(dev).bool().permute(0, 2, 1), 2, cameras)
    boxes = padded_boxes(mboxes, cfg.padding, cfg.min_box, (h, w)) * visible[..., None]
    mboxes = mboxes * visible[..., None]

    s = cfg.crop_size
    # RGB: for each (world, view) a 2-deep stack [side camera v, hand camera v]; each object's
    # box samples the slice it needs (hand if held), all in one grid_sample call.
    img = rgb.permute(0, 1, 4, 2, 3).to(torch.float32).div_(255.0)  # (W, ncam, 3, H, W)
    img = img.view(nw, 2, 2, 3, h, w).transpose(1, 2).reshape(nw * 2, 2, 3, h, w)
    rgb_crops = crop_and_resize(
        img, boxes.transpose(1, 2).reshape(nw * 2, nobj, 4), s,
        source=held[:, None, :].expand(nw, 2, nobj).reshape(nw * 2, nobj).long())
    rgb_crops = rgb_crops.view(nw, 2, nobj, 3, s, s).transpose(1, 2)  # (W, K, 2, 3, S, S)
    # Grids are the same for every image: crop all boxes from one grid image.
    grids = coordinate_grids((h, w), device=dev)[None]
    grid_crops = crop_and_resize(grids, boxes.reshape(1, -1, 4), s).view(nw, nobj, 2, 4, s, s)
    grid_crops = grid_crops * (~held)[..., None, None, None, None]
    crops = torch.cat([rgb_crops, grid_crops], dim=3) * visible[..., None, None, None]
    images = crops.reshape(nw, nobj, 2 * CHANNELS_PER_VIEW, s, s).contiguous()
    return images, boxes, mboxes, visible, cameras


# ------------------------------------------------------------------------------- observer
class FactoredObserver:
    """Renders all worlds of a :class:`sim.env.BatchedEnv` and returns their factored state.

    ``observe()`` renders the side and hand cameras of every world (one MJWarp batch render) and
    builds a :class:`FactoredState` on the env's device. ``observe_frames`` does the same from
    frames rendered elsewhere.
    """

    def __init__(self, env: BatchedEnv, config: ObservationConfig | None = None,
                 renderer: BatchRenderer | None = None) -> None:
        from sim.render import BatchRenderer

        self.env = env
        self.config = config or default_config()
        if self.config.box_source not in BOX_SOURCES:
            raise ValueError(f"unknown box_source {self.config.box_source!r}; "
                             f"choose one of {BOX_SOURCES}")
        self.renderer = renderer or BatchRenderer(env, hand_cameras=True, segmentation=True)
        if len(self.renderer.camera_ids) != 4:
            raise ValueError("the renderer must include the hand cameras (hand_cameras=True)")
        self._obj_body = torch.as_tensor(env.index.obj_body, device=env.torch_device,
                                         dtype=torch.long)

    def colors(self) -> list[tuple[float, ...]]:
        """The unique block colours in slot order (for ``box_source='hsv'``)."""
        from sim.scene import DISTINCT_COLORS

        if self.env.config.colors != "distinct":
            raise ValueError("box_source='hsv' needs uniquely coloured blocks: "
                             "build the env with EnvConfig(colors='distinct')")
        return list(DISTINCT_COLORS[: self.env.nobj])

    def render(self) -> tuple[torch.Tensor, torch.Tensor]:
        """RGB (nworld, 4, H, W, 3) uint8 and geom ids (nworld, 4, H, W) of all cameras."""
        rgb, seg = self.renderer.render()
        return rgb, seg

    def object_boxes(self, rgb: torch.Tensor, seg: torch.Tensor | None,
                     box_source: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Tight boxes (nworld, ncam, nobj, 4) and visibility (nworld, ncam, nobj) per camera."""
        source = box_source or self.config.box_source
        if source == "segmentation":
            if seg is None:
                raise ValueError("box_source='segmentation' needs the segmentation render")
            return segmentation_boxes(seg, self.env.index.obj_geom)
        if source == "hsv":
            c = self.config
            return hsv_boxes(rgb, self.colors(), c.hsv_hue_tol, c.hsv_sat_scale,
                             c.hsv_min_saturation, c.hsv_min_value, c.hsv_min_pixels)
        raise ValueError(f"unknown box_source {source!r}; choose one of {BOX_SOURCES}")

    def in_workspace(self, in_hand: torch.Tensor) -> torch.Tensor:
        """(nworld, nobj) bool: centre inside the workspace (+ margin) and above the table, or
        held."""
        centers = self.env.xpos[:, self._obj_body].to(torch.float64)
        flags = workspace_flags(centers, self.config.workspace_margin, self.config.min_height)
        return flags | in_hand.to(flags.device)

    def observe_frames(self, rgb: torch.Tensor, seg: torch.Tensor | None,
                       box_source: str | None = None,
                       in_hand: torch.Tensor | np.ndarray | None = None) -> FactoredState:
        """The factored state of already rendered frames (``in_hand`` defaults to ``env.held``)."""
        held = self.env.held if in_hand is None else in_hand
        held = torch.as_tensor(np.asarray(held) if not isinstance(held, torch.Tensor) else held,
                               device=rgb.device).bool()
        obj_boxes, obj_visible = self.object_boxes(rgb, seg, box_source)
        images, boxes, mboxes, visible, cameras = factor_views(
            rgb, obj_boxes, obj_visible, held, self.config)
        return FactoredState(images=images, boxes=boxes, mask_boxes=mboxes, visible=visible,
                             in_hand=held, in_workspace=self.in_workspace(held),
                             cameras=cameras)

    def observe(self, box_source: str | None = None) -> FactoredState:
        """Render every world and return its factored state.

        ``box_source`` ('segmentation' or 'hsv') overrides ``config.box_source``.
        """
        rgb, seg = self.render()
        return self.observe_frames(rgb, seg, box_source)


__all__ = [
    "BOX_SOURCES", "CHANNELS_PER_VIEW", "HAND_VIEWS", "SIDE_VIEWS", "FactoredObserver",
    "FactoredState", "ObservationConfig", "coordinate_grids", "crop_and_resize",
    "default_config", "factor_views", "hsv_boxes", "mask_boxes", "padded_boxes",
    "segmentation_boxes", "workspace_flags",
]
