"""Tests of the factored observation (sim/observation.py): crop geometry, padding, resizing,
occlusion and in-hand handling on synthetic tensors, and on real MJWarp renders (CPU)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from sim.env import BatchedEnv, EnvConfig
from sim.observation import (
    FactoredObserver,
    coordinate_grids,
    crop_and_resize,
    default_config,
    factor_views,
    hsv_boxes,
    mask_boxes,
    padded_boxes,
    segmentation_boxes,
    workspace_flags,
)
from sim.scene import DISTINCT_COLORS

H = 90


def _lin(i: float) -> float:
    """Value of the x (or y) grid at pixel-centre coordinate i of a 90 px image."""
    return -1.0 + 2.0 * i / (H - 1)


# ------------------------------------------------------------------------------ synthetic
def test_coordinate_grids_span_minus_one_to_one_and_mirror():
    g = coordinate_grids(H)
    assert g.shape == (4, H, H) and g.dtype == torch.float32
    assert g[0, 5, 0] == -1 and g[0, 5, -1] == 1 and g[1, 0, 7] == -1 and g[1, -1, 7] == 1
    torch.testing.assert_close(g[2], g[0].flip(-1))
    torch.testing.assert_close(g[3], g[1].flip(-2))
    torch.testing.assert_close(g[2], -g[0])
    torch.testing.assert_close(g[0, 3, 30], torch.tensor(_lin(30)))


def test_mask_boxes_are_tight_with_exclusive_end():
    m = torch.zeros(2, H, H, dtype=torch.bool)
    m[0, 10:20, 30:33] = True
    m[0, 50, 70] = True
    boxes, vis = mask_boxes(m)
    assert boxes[0].tolist() == [30, 10, 71, 51] and vis.tolist() == [True, False]
    assert boxes[1].tolist() == [0, 0, 0, 0]


def test_padding_is_four_pixels_and_minimum_is_eighteen():
    b = torch.tensor([
        [40, 40, 60, 70],   # big: +4 px on each side
        [40, 40, 45, 46],   # small: grown symmetrically to 18 x 18
        [40, 40, 49, 50],   # 9 x 10 -> 17 x 18 after padding -> 18 x 18 (odd deficit: right)
        [0, 0, 3, 3],       # top-left corner: shifted inward, size kept
        [88, 85, 90, 90],   # bottom-right corner
        [0, 10, 30, 20],    # padding hits the left edge: shifted, width 38 kept
        [0, 0, 90, 90],     # larger than the image: clipped
    ])
    out = padded_boxes(b, 4, 18, H)
    assert out.tolist() == [
        [36, 36, 64, 74],
        [34, 34, 52, 52],
        [36, 36, 54, 54],
        [0, 0, 18, 18],
        [72, 72, 90, 90],
        [0, 6, 38, 24],
        [0, 0, 90, 90],
    ]
    w, h = out[:, 2] - out[:, 0], out[:, 3] - out[:, 1]
    assert (w >= 18).all() and (h >= 18).all() and (out >= 0).all() and (out <= H).all()
    # Padding is symmetric around the mask (away from the borders).
    assert ((out[:3, 0] + out[:3, 2]) - (b[:3, 0] + b[:3, 2])).abs().max() <= 1


def test_crop_of_grids_gives_expected_values_at_corners_and_centre():
    grids = coordinate_grids(H)[None]
    boxes = torch.tensor([[[10, 20, 28, 38], [30, 40, 66, 76]]])  # 18 px and 36 px boxes
    crops = crop_and_resize(grids, boxes, 18)
    assert crops.shape == (1, 2, 4, 18, 18)
    # 18 px box: an exact copy of the box's pixels.
    torch.testing.assert_close(crops[0, 0], grids[0, :, 20:38, 10:28])
    c = crops[0, 0]
    assert c[0, 0, 0] == pytest.approx(_lin(10)) and c[0, 0, -1] == pytest.approx(_lin(27))
    assert c[1, 0, 0] == pytest.approx(_lin(20)) and c[1, -1, 0] == pytest.approx(_lin(37))
    # 36 px box: output pixel j samples pixel-centre coordinate x0 + 2 j + 0.5.
    c = crops[0, 1]
    assert c[0, 0, 0] == pytest.approx(_lin(30.5)) and c[0, 0, -1] == pytest.approx(_lin(64.5))
    assert c[1, 0, 0] == pytest.approx(_lin(40.5)) and c[1, -1, 0] == pytest.approx(_lin(74.5))
    assert c[2, 0, 0] == pytest.approx(-_lin(30.5)) and c[3, -1, 0] == pytest.approx(-_lin(74.5))
    # Centre of the crop = centre of the box (pixel-centre coordinate 47.5 / 57.5).
    assert c[0, 8:10, 8:10].mean() == pytest.approx(_lin(47.5), abs=1e-6)
    assert c[1, 8:10, 8:10].mean() == pytest.approx(_lin(57.5), abs=1e-6)


def test_resize_of_a_gradient_is_exact_and_matches_opencv():
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32),
                            torch.arange(H, dtype=torch.float32), indexing="ij")
    grad = torch.stack([0.01 * xs, 0.007 * ys, 0.003 * xs + 0.004 * ys + 0.1])[None]
    boxes = torch.tensor([[[5, 7, 50, 30], [60, 2, 90, 90], [0, 0, 18, 18]]])
    crops = crop_and_resize(grad, boxes, 18)
    for k, (x0, y0, x1, y1) in enumerate(boxes[0].tolist()):
        u = x0 + (torch.arange(18) + 0.5) * (x1 - x0) / 18 - 0.5
        v = y0 + (torch.arange(18) + 0.5) * (y1 - y0) / 18 - 0.5
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        expect = torch.stack([0.01 * uu, 0.007 * vv, 0.003 * uu + 0.004 * vv + 0.1])
        torch.testing.assert_close(crops[0, k], expect, atol=1e-5, rtol=0)
    # Random RGB: same as cv2.resize(crop, INTER_LINEAR) for boxes of at least 18 px.
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (H, H, 3)).astype(np.float32)
    crops = crop_and_resize(torch.from_numpy(img).permute(2, 0, 1)[None], boxes, 18)
    for k, (x0, y0, x1, y1) in enumerate(boxes[0].tolist()):
        ref = cv2.resize(img[y0:y1, x0:x1], (18, 18), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(crops[0, k].permute(1, 2, 0).numpy(), ref, atol=1e-3)


def test_crop_from_an_image_stack_picks_the_requested_slice():
    imgs = torch.stack([torch.full((1, H, H), 1.0), torch.full((1, H, H), 2.0)])[None]
    boxes = torch.tensor([[[0, 0, 18, 18], [10, 10, 40, 40]]])
    out = crop_and_resize(imgs, boxes, 18, source=torch.tensor([[1, 0]]))
    torch.testing.assert_close(out[0, 0], torch.full((1, 18, 18), 2.0))
    torch.testing.assert_close(out[0, 1], torch.full((1, 18, 18), 1.0))
    # No leakage between slices: a huge other slice contributes nothing.
    imgs = torch.stack([torch.zeros(1, H, H), torch.full((1, H, H), 1e6)])[None]
    out = crop_and_resize(imgs, boxes, 18, source=torch.tensor([[0, 0]]))
    assert (out == 0).all()


def _synthetic_scene(nw: int = 2, nobj: int = 3):
    rng = np.random.default_rng(1)
    rgb = torch.from_numpy(rng.integers(0, 256, (nw, 4, H, H, 3), dtype=np.uint8))
    seg = torch.full((nw, 4, H, H), -1, dtype=torch.int32)
    for w in range(nw):
        for c in range(4):
            for k in range(nobj):
                x, y = 10 + 25 * k + w, 20 + 3 * c
                seg[w, c, y:y + 8, x:x + 6] = 100 + k
    return rgb, seg, [100 + k for k in range(nobj)]


def test_occluded_view_gives_zero_crop_and_flag():
    rgb, seg, ids = _synthetic_scene()
    seg[0, 0][seg[0, 0] == ids[1]] = -1  # object 1 hidden in side view 0 of world 0
    boxes, vis = segmentation_boxes(seg, ids)
    assert boxes.shape == (2, 4, 3, 4) and not vis[0, 0, 1] and vis.sum() == 2 * 4 * 3 - 1
    held = torch.zeros(2, 3, dtype=torch.bool)
    images, crop, _, visible, cams = factor_views(rgb, boxes, vis, held)
    assert images.shape == (2, 3, 14, 18, 18) and images.dtype == torch.float32
    assert visible[0, 1].tolist() == [False, True] and visible.sum() == 2 * 3 * 2 - 1
    assert (images[0, 1, :7] == 0).all() and crop[0, 1, 0].tolist() == [0, 0, 0, 0]
    assert images[0, 1, 7:10].abs().sum() > 0 and images[0, 1, 10:14].abs().sum() > 0
    assert (cams[..., 0] == 0).all() and (cams[..., 1] == 1).all()
    # A visible view: its RGB is the resized crop of its box, the grids are the cropped grids.
    x0, y0, x1, y1 = crop[1, 2, 1].tolist()
    assert (x1 - x0, y1 - y0) == (18, 18)
    ref = rgb[1, 1, y0:y1, x0:x1].permute(2, 0, 1).float() / 255
    torch.testing.assert_close(images[1, 2, 7:10], ref)
    torch.testing.assert_close(images[1, 2, 10:14], coordinate_grids(H)[:, y0:y1, x0:x1])


def test_in_hand_object_uses_hand_views_with_zero_grids_synthetic():
    rgb, seg, ids = _synthetic_scene()
    boxes, vis = segmentation_boxes(seg, ids)
    held = torch.tensor([[False, True, False], [False, False, False]])
    images, crop, _, visible, cams = factor_views(rgb, boxes, vis, held)
    assert cams[0, 1].tolist() == [2, 3] and cams[0, 0].tolist() == [0, 1]
    assert visible[0, 1].all()
    assert (images[0, 1, 3:7] == 0).all() and (images[0, 1, 10:14] == 0).all()
    for v in range(2):
        x0, y0, x1, y1 = crop[0, 1, v].tolist()
        ref = rgb[0, 2 + v, y0:y1, x0:x1].permute(2, 0, 1).float() / 255
        torch.testing.assert_close(images[0, 1, 7 * v:7 * v + 3], ref)
    assert images[0, 0, 3:7].abs().sum() > 0


def test_hsv_boxes_on_synthetic_rectangles():
    img = np.full((2, H, H, 3), 140, np.uint8)
    colors = DISTINCT_COLORS[:3]
    for k, c in enumerate(colors):
        shade = 0.6 + 0.2 * k  # shading scales RGB; hue and saturation stay
        img[0, 10 + 20 * k:20 + 20 * k, 5 + 10 * k:12 + 10 * k] = np.round(
            np.array(c[:3]) * 255 * shade)
    boxes, vis = hsv_boxes(img, colors)
    assert vis.tolist() == [[True, True, True], [False, False, False]]
    for k in range(3):
        assert boxes[0, k].tolist() == [5 + 10 * k, 10 + 20 * k, 12 + 10 * k, 20 + 20 * k]
    b2, _ = hsv_boxes(torch.from_numpy(img)[None], colors)  # batched input of any shape
    assert b2.shape == (1, 2, 3, 4) and torch.equal(b2[0], boxes)


def test_workspace_flags():
    c = torch.tensor([[0.5, 0.0, 0.015], [0.66, 0.16, 0.015], [0.68, 0.0, 0.015],
                      [0.5, -0.18, 0.015], [0.5, 0.0, -0.01], [0.30, 0.0, 0.3]])
    assert workspace_flags(c).tolist() == [True, True, False, False, False, False]


# ---------------------------------------------------------------------------- MJWarp renders
@pytest.fixture(scope="module")
def shapes_observer() -> FactoredObserver:
    return FactoredObserver(BatchedEnv(EnvConfig(env="shapes", nworld=2, seed=4,
                                                 colors="distinct")))


@pytest.fixture(scope="module")
def cubes_initial() -> tuple[FactoredObserver, torch.Tensor, torch.Tensor]:
    obs = FactoredObserver(BatchedEnv(EnvConfig(env="cubes", nworld=2, seed=7,
                                                colors="distinct")))
    rgb, seg = obs.render()
    return obs, rgb, seg


@pytest.fixture(scope="module")
def cubes_picked(cubes_initial):
    obs, _, _ = cubes_initial
    env = obs.env
    pos, _ = env.object_poses()
    result = env.step(pos[:, 2, :2])  # pick cube 2 in both worlds
    assert result.held[:, 2].all() and result.held.sum() == 2
    rgb, seg = obs.render()
    return obs, rgb, seg


def _assert_hsv_matches_segmentation(obs, rgb, seg, cams):
    sb, sv = obs.object_boxes(rgb, seg, "segmentation")
    hb, hv = obs.object_boxes(rgb, seg, "hsv")
    sb, sv, hb, hv = sb[:, cams], sv[:, cams], hb[:, cams], hv[:, cams]
    assert sv.any()
    assert torch.equal(sv, hv)
    assert (sb - hb).abs().max() <= 2


def test_hsv_boxes_match_segmentation_on_renders(shapes_observer, cubes_initial):
    rgb, seg = shapes_observer.render()
    _assert_hsv_matches_segmentation(shapes_observer, rgb, seg, [0, 1])
    obs, rgb, seg = cubes_initial
    _assert_hsv_matches_segmentation(obs, rgb, seg, [0, 1])
    assert obs.object_boxes(rgb, seg)[1][:, :2].all()  # all 6 cubes seen from both sides


def test_observe_shapes_and_flags(shapes_observer):
    env = shapes_observer.env
    for source in ("segmentation", "hsv"):
        st = shapes_observer.observe(box_source=source)
        assert st.images.shape == (2, env.nobj, 14, 18, 18) and st.images.dtype == torch.float32
        assert st.boxes.shape == (2, env.nobj, 2, 4) and st.visible.shape == (2, env.nobj, 2)
        assert st.in_hand.shape == st.in_workspace.shape == (2, env.nobj)
        assert not st.in_hand.any() and st.in_workspace.all() and st.visible.all()
        assert st.images[:, :, :3].max() <= 1 and st.images.min() >= -1
        size = st.boxes[..., 2:] - st.boxes[..., :2]
        assert (size >= 18).all()
        assert torch.equal(st.mask_boxes[..., :2] - st.boxes[..., :2] >= 0,
                           torch.ones_like(st.boxes[..., :2], dtype=torch.bool))


def test_object_outside_the_workspace_is_flagged_and_cropped_normally(shapes_observer):
    env = shapes_observer.env
    qpos = env.sample_placements(1)
    qpos[0, 0, :2] = (0.50, 0.20)  # cube 0: 5 cm beyond the workspace's y edge
    env.reset(np.array([False, True]), block_qpos=qpos)
    st = shapes_observer.observe()
    assert st.in_workspace[0].all() and not st.in_workspace[1, 0] and st.in_workspace[1, 1:].all()
    assert st.visible[1, 0].any()
    v = int(st.visible[1, 0].long().argmax())
    assert st.images[1, 0, 7 * v:7 * v + 7].abs().sum() > 0
    assert (st.images[1, 0, 7 * v + 3] != 0).any()  # grids kept


def test_in_hand_object_is_cropped_from_hand_views(cubes_picked):
    obs, rgb, seg = cubes_picked
    _assert_hsv_matches_segmentation(obs, rgb, seg, [0, 1, 2, 3])
    for source in ("segmentation", "hsv"):
        st = obs.observe_frames(rgb, seg, box_source=source)
        assert st.in_hand[:, 2].all() and st.in_hand.sum() == 2
        assert st.cameras[:, 2].tolist() == [[2, 3], [2, 3]]
        assert (st.cameras[:, [0, 1, 3, 4, 5]] == torch.tensor([0, 1])).all()
        assert st.visible[:, 2].all()
        held = st.images[:, 2]
        assert (held[:, 3:7] == 0).all() and (held[:, 10:14] == 0).all()
        assert held[:, 0:3].sum() > 0 and held[:, 7:10].sum() > 0
        for w in range(2):
            for v in range(2):
                x0, y0, x1, y1 = st.boxes[w, 2, v].tolist()
                ref = crop_and_resize(
                    rgb[w, 2 + v].permute(2, 0, 1)[None].float() / 255,
                    st.boxes[w, 2, v][None, None], 18)[0, 0]
                torch.testing.assert_close(held[w, 7 * v:7 * v + 3], ref)
                # The crop really contains the held cube (its colour dominates the mask box).
                m = seg[w, 2 + v, y0:y1, x0:x1] == int(obs.env.index.obj_geom[2])
                assert m.float().mean() > 0.2
        assert st.in_workspace.all()  # held objects count as in the workspace
        others = st.images[:, [0, 1, 3, 4, 5]]
        assert (others[:, :, 3:7].abs().sum(dim=(-1, -2, -3)) > 0).all()


def test_default_config_is_the_papers():
    c = default_config()
    assert (c.crop_size, c.padding, c.min_box, c.box_source) == (18, 4, 18, "segmentation")
