"""State-based policies for the batched pick-and-place simulator.

Every policy is built as ``Policy(task, kinds, nworld, rng)`` and offers ``reset(mask)`` and
``act(pos, quat, held) -> (nworld, 2)`` actions, one workspace (x, y) per world: with the hand
empty the arm picks whatever is highest at (x, y); holding, it places the held object so that its
centre lands at (x, y + dy) on top of whatever is highest there, where dy is the held object's y
offset from the pick point.

* :class:`OptimalExpert` builds the task's structure, closed loop (see its docstring).
* :class:`CubesDataPolicy` is the paper's Cubes data-collection policy (Appendix "Expert
  Policies"): with 70 % pick a random uncovered cube (hand empty) or place on top of a random
  other cube (holding), otherwise a uniformly random workspace coordinate; N(0, 1 cm) noise on
  every action, clipped to the workspace.
* :class:`ShapesDataPolicy`: with 80 % the task's :class:`OptimalExpert` action (standing in for
  the paper's trained SDQfD agents), otherwise a pick of a random object (50 %) or of a random
  location, or a place at a random location.
* :class:`RandomPolicy`: uniform in the workspace.
"""

from __future__ import annotations

import copy
from typing import Protocol

import numpy as np
import torch

from sim.blocks import WORKSPACE_HI, WORKSPACE_LO
from sim.tasks import CONTACT_GAP, TABLE_GAP, Task, half_sizes, upright, world_half_extents

SITE_MARGIN = 0.02
"""A planned structure's footprint stays this far inside the workspace."""
CLEAR_XY = np.array([0.015, 0.005])
"""Minimum gap (x, y) between a planned block and any foreign object: room for a finger along x;
blocks adjacent along y may nearly touch."""
AWAY_CLEAR = 0.02
"""Gap kept around an object put down out of the way, and around the structure's footprint."""
IN_PLACE_XY = 0.01
"""A planned block within this distance of its target counts as in place (while building)."""
PLAN_MATCH_XY = 0.003
"""When choosing a site, an object counts as already in place only this close to its target."""
IN_PLACE_Z = 0.01
GRID_STEP = 0.01
DRAW_WINDOW = 64
"""Worlds whose new plans are drawn and tracked together (:meth:`OptimalExpert._draw_in_order`):
a free-spot draw among them redoes the rest of the window, so a window bounds that cost."""
PLAN_BATCH_ELEMENTS = {"cpu": 2_000_000, "cuda": 32_000_000}
"""Planning scores at most this many (world, site, part, object) combinations per batch."""
PAD_ZONE_X = (0.03, 0.035)
"""Where the open hand's finger pads descend, as |x| offsets from the pick point [m]
(a 6 cm opening between 0.5 cm thick pads, closing along x); see :mod:`sim.scene`."""
PAD_ZONE_Y = 0.01
"""Half width of a pad along y [m]."""
PAD_MARGIN = 0.005
"""Gap kept between a descending pad and a planned block [m]."""


class Policy(Protocol):
    """Constructor ``(task, kinds, nworld, rng)``; state-based, one (x, y) action per world."""

    def reset(self, mask: np.ndarray | None = None) -> None: ...

    def act(self, pos: np.ndarray, quat: np.ndarray, held: np.ndarray) -> np.ndarray: ...


def _mask(mask, nworld: int) -> np.ndarray:
    if mask is None:
        return np.ones(nworld, dtype=bool)
    return np.asarray(mask, dtype=bool).reshape(nworld)


def _uniform(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(WORKSPACE_LO, WORKSPACE_HI, size=(n, 2))


def _covered(pos: np.ndarray, he: np.ndarray, held: np.ndarray) -> np.ndarray:
    """(..., N) bool: some other, non-held object of the same world rests on the object
    (``pos``, ``he`` (..., N, 3), ``held`` (..., N): one world or a batch of them)."""
    d = pos[..., :, None, :] - pos[..., None, :, :]  # m - n
    bottom, top = pos[..., 2] - he[..., 2], pos[..., 2] + he[..., 2]
    gap = bottom[..., :, None] - top[..., None, :]
    overlap = np.all(np.abs(d[..., :2]) < he[..., :, None, :2] + he[..., None, :, :2], axis=-1)
    on = overlap & (np.abs(gap) <= CONTACT_GAP) & (d[..., 2] > 0) & ~held[..., :, None]
    on &= ~np.eye(pos.shape[-2], dtype=bool)
    return on.any(axis=-2)


def _near(t, o, tol):
    """(…, P, N) bool: centre ``o`` (3, …, 1, N) within ``tol`` of target ``t`` (3, …, P, 1) in
    x-y and within ``IN_PLACE_Z`` in z. Coordinates come first (contiguous component planes);
    works on numpy arrays and torch tensors alike."""
    dx, dy = t[0] - o[0], t[1] - o[1]
    return ((dx * dx + dy * dy) ** 0.5 <= tol) & (abs(t[2] - o[2]) <= IN_PLACE_Z)


def _intrudes(t, half, o, oh):
    """(…, P, N) bool: an object (centre ``o``, half extents ``oh``, (3, …, 1, N)) intrudes into
    the volume of half size ``half`` (3, P, 1) around target ``t`` (3, …, P, 1). Works on numpy
    arrays and torch tensors alike."""
    xy = (abs(t[0] - o[0]) < half[0] + oh[0]) & (abs(t[1] - o[1]) < half[1] + oh[1])
    part_bottom = t[2] - half[2]
    part_top = t[2] + half[2]
    return xy & (o[2] + oh[2] > part_bottom + 0.003) & (o[2] - oh[2] < part_top)


def _pad_hits(t, half, o):
    """(…, P, N) bool: picking the object at ``o`` (3, …, 1, N) brings an open finger pad down
    onto the block of half size ``half`` (3, P, 1) at target ``t`` (3, …, P, 1). Works on numpy
    arrays and torch tensors alike."""
    hx, hy = half[0] + PAD_MARGIN, half[1] + PAD_MARGIN
    dx = abs(t[0] - o[0])
    hit_x = (dx + hx > PAD_ZONE_X[0]) & (dx - hx < PAD_ZONE_X[1])
    return hit_x & (abs(t[1] - o[1]) < hy + PAD_ZONE_Y)


def _planes(x, axis: int):
    """Move coordinate axis ``axis`` of ``x`` (numpy or torch) to the front, contiguous."""
    if isinstance(x, torch.Tensor):
        return torch.movedim(x, axis, 0).contiguous()
    return np.ascontiguousarray(np.moveaxis(x, axis, 0))


class OptimalExpert:
    """Builds the task's structure from any state, closed loop.

    Per world it keeps a plan: a site, a mirror ``flip`` of the task layout and an object slot
    for every part (build order = ``task.build_order``). Plans are chosen from the current state:
    candidate sites are those that put a bottom-level part onto an upright, uncovered object of
    the right kind lying on the table (an *anchor*) plus a 1 cm grid of free sites, each under the
    four mirror images of the layout; a site is valid if its footprint is at least
    ``SITE_MARGIN`` inside the workspace and no other object is within ``CLEAR_XY`` of a planned
    block. The valid site with the most parts already in place, less one for every object whose
    pick would bring an open finger pad down onto a planned block, wins (ties broken by ``rng``);
    if no site is free, the one with the fewest blocking objects, which are then cleared away.

    While building, a part's target follows the actual positions of its (placed) supports and is
    pushed clear of placed neighbours that would overlap it; a part is in place within
    ``IN_PLACE_XY`` / ``IN_PLACE_Z`` of that target and upright. Place actions subtract the held
    object's y offset from its pick point (measured from the previous state and action).

    Each step: if a part that was in place has moved (toppled or taken), re-plan; if the hand
    holds the next part's object and its target is clear, place it there; if it holds anything
    else, put it down at a free spot away from the site; with the hand empty, pick whatever
    occupies the next target, else the next part's object. Once every part is in place it picks
    at an empty spot (a no-op).

    The candidate sites of all worlds that (re)plan in a step are scored together with torch on
    ``device`` (the env's device: thousands of worlds' sites at once on a GPU). Tracking the
    plans, choosing the new plans' objects and choosing the actions run for all worlds at once
    in numpy; what draws from ``rng`` (a site among the best, a free spot) runs per world, in
    world order, so the draws follow the world-by-world order of the loop this replaced.
    """

    def __init__(self, task: Task, kinds, nworld: int, rng: np.random.Generator,
                 device: str | torch.device = "cpu"):
        self.task = task
        self.kinds = tuple(kinds)
        self.nworld = int(nworld)
        self.rng = rng
        self.nobj = len(self.kinds)
        self._kind = np.array([int(k) for k in self.kinds])
        self._part_kind = np.array([int(k) for k in task.kinds])
        self._part_half = half_sizes(task.kinds)
        self._obj_half = half_sizes(self.kinds)
        self._order = np.array(task.build_order, dtype=np.int64)
        self._offsets = np.array([p.offset for p in task.parts])  # (P, 3)
        ground = np.flatnonzero([p.level == 0 for p in task.parts])
        self._anchor_kind = self._part_kind[ground, None] == self._kind[None, :]
        self._anchor_off = self._offsets[ground]
        """(G, N) object n may anchor bottom-level part g; (G, 3) the part's offset."""
        flips = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
        self._flips = flips
        gx = np.arange(WORKSPACE_LO[0], WORKSPACE_HI[0] + 1e-9, GRID_STEP)
        gy = np.arange(WORKSPACE_LO[1], WORKSPACE_HI[1] + 1e-9, GRID_STEP)
        self._grid = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        # Grid sites under each mirror image, kept where the footprint fits the workspace.
        sites = np.repeat(self._grid, len(flips), axis=0)
        gflips = np.tile(flips, (len(self._grid), 1))
        keep = self._inside(self._layout(sites, gflips))
        self._grid_targets = self._layout(sites[keep], gflips[keep])
        self.device = torch.device(device)
        """Where site candidates are scored (many worlds and sites at once)."""
        t = {"dtype": torch.float64, "device": self.device}
        self._part_half_t = torch.as_tensor(self._part_half, **t)
        self._kind_match = self._part_kind[:, None] == self._kind[None, :]
        self._kind_match_t = torch.as_tensor(self._kind_match, device=self.device)
        self._grid_targets_t = torch.as_tensor(self._grid_targets, **t)
        self.planned = np.zeros(self.nworld, dtype=bool)
        """(W,) the worlds that have a plan (cleared by :meth:`reset`)."""
        self.slots = np.zeros((self.nworld, task.nparts), dtype=np.int64)
        """(W, P) the object slot of each part of a world's plan (stale where not ``planned``)."""
        self._targets = np.zeros((self.nworld, task.nparts, 3))
        """(W, P, 3) the part targets of a world's plan, as laid out at its site."""
        self._placed = np.zeros((self.nworld, task.nparts), dtype=bool)
        """(W, P) the parts in place at the last step (a plan whose part leaves its place is
        re-planned)."""
        self._prev_pos = np.zeros((self.nworld, self.nobj, 3))
        self._prev_held = np.zeros((self.nworld, self.nobj), dtype=bool)
        self._prev_action = np.zeros((self.nworld, 2))
        self._has_prev = np.zeros(self.nworld, dtype=bool)
        self._dy = np.zeros(self.nworld)

    # ---------------------------------------------------------------------------------------
    def reset(self, mask: np.ndarray | None = None) -> None:
        m = _mask(mask, self.nworld)
        self.planned[m] = False
        self._has_prev[m] = False
        self._dy[m] = 0.0

    def record_actions(self, actions: np.ndarray) -> None:
        """Tell the expert which actions were executed (when a wrapper overrides some)."""
        self._prev_action = np.array(actions, dtype=np.float64).reshape(self.nworld, 2)

    def act(self, pos: np.ndarray, quat: np.ndarray, held: np.ndarray) -> np.ndarray:
        pos = np.asarray(pos, dtype=np.float64)
        held = np.asarray(held, dtype=bool)
        he = world_half_extents(self.kinds, quat)
        up = upright(self.kinds, quat)
        self._update_dy(pos, held)
        # Every world's plan is tracked and acted on at once; worlds without a plan, or whose
        # placed part moved, plan now (their sites scored together, the expensive part).
        targets, slots = self._targets, self.slots  # a new plan is written into both
        state = pos, he, up, held
        tracked, in_place = self._track(targets, slots, *state)
        replan = ~self.planned | np.any(self._placed & ~in_place, axis=1)
        decision = self._decide(tracked, slots, in_place, pos, he, held)
        xy, free, free_half, exclude = decision
        scored = self._score_sites(np.flatnonzero(replan).tolist(), *state)
        start, order = 0, np.flatnonzero(replan | free)
        while start < len(order):  # draws in world order; see _draw_in_order
            start = self._draw_in_order(order, start, min(len(order), start + DRAW_WINDOW),
                                        replan, scored, state, targets, slots, tracked,
                                        in_place, decision)
        holding = held.any(axis=1)
        xy[holding, 1] -= self._dy[holding]  # a place: the held object's offset from its pick
        out = np.clip(xy, WORKSPACE_LO, WORKSPACE_HI)
        self._placed = in_place
        self._prev_pos = pos.copy()
        self._prev_held = held.copy()
        self._prev_action = out.copy()
        self._has_prev[:] = True
        return out

    def _draw_in_order(self, order, start, stop, replan, scored, state, targets, slots,
                       tracked, in_place, decision) -> int:
        """Plan the worlds of ``order[start:stop]`` that re-plan and put down at free spots
        those that do, drawing from ``rng`` in world order, as a world-by-world loop would
        (arrays updated in place). Whether a new plan's first action is a free spot is known
        only once it is tracked; a world holding something is tracked on its own at once, the
        others together afterwards. An empty hand rarely goes to a free spot at once (only when
        the new plan's structure stands already); where one does, its draw belongs right after
        its plan's, so the draws after it are undone: returns where to go on (``stop`` when
        done). The window ``stop - start`` bounds what an undo redoes."""
        pos, he, up, held = state
        xy, free, free_half, exclude = decision
        arrays = state, targets, slots, tracked, in_place, decision
        drawn = {}
        for j in range(start, stop):
            w = order[j]
            if replan[w]:
                targets[w] = self._choose(scored[w])
                if not held[w].any():
                    drawn[w] = j, copy.deepcopy(self.rng.bit_generator.state)
                    continue
                self._assign(np.array([w]), scored, state, targets, slots)
                self._first_action(np.array([w]), *arrays)
            if free[w]:
                xy[w] = self._free_spot(free_half[w], pos[w], he[w], held[w], targets[w],
                                        exclude[w])
        if not drawn:
            return stop
        new = np.array(list(drawn))
        self._assign(new, scored, state, targets, slots)
        self._first_action(new, *arrays)
        if not free[new].any():
            return stop
        w = new[free[new]][0]
        j, self.rng.bit_generator.state = drawn[w]
        xy[w] = self._free_spot(free_half[w], pos[w], he[w], held[w], targets[w], exclude[w])
        return j + 1

    def _first_action(self, new, state, targets, slots, tracked, in_place, decision) -> None:
        """Track the new plans of the worlds ``new`` and decide their actions (into the
        arrays of :meth:`act`)."""
        pos, he, up, held = (x[new] for x in state)
        tracked[new], in_place[new] = self._track(targets[new], slots[new], pos, he, up, held)
        for x, y in zip(decision, self._decide(tracked[new], slots[new], in_place[new], pos,
                                               he, held), strict=True):
            x[new] = y

    # ---------------------------------------------------------------------------------------
    def _update_dy(self, pos, held):
        now = held.any(axis=1)
        picked = self._has_prev & ~self._prev_held.any(axis=1) & now
        k = held[picked].argmax(axis=1)  # the first held object
        self._dy[picked] = self._prev_pos[picked, k, 1] - self._prev_action[picked, 1]
        fresh = now & ~self._has_prev
        self._dy[fresh] = 0.0
        self._dy[~now] = 0.0

    def _match(self, targets, pos, up, held, tol):
        """(B, P, N) bool: object n sits in place as part p (``targets`` (B, P, 3), ``pos``
        (B, N, 3), ``up``, ``held`` (B, N))."""
        ok = _near(_planes(targets[:, :, None, :], -1), _planes(pos[:, None], -1), tol)
        return ok & self._kind_match[None] & (up & ~held)[:, None, :]

    def _layout(self, sites, flips):
        """Target centres (C, P, 3) of the parts for sites (C, 2) under mirror ``flips``."""
        off = self._offsets
        targets = np.empty((len(sites), self.task.nparts, 3))
        targets[..., :2] = sites[:, None, :] + flips[:, None, :] * off[None, :, :2]
        targets[..., 2] = off[None, :, 2]
        return targets

    def _inside(self, targets):
        """(C,) bool: every part's footprint is at least ``SITE_MARGIN`` inside the workspace."""
        lo = targets[..., :2] - self._part_half[None, :, :2]
        hi = targets[..., :2] + self._part_half[None, :, :2]
        return np.all(lo >= WORKSPACE_LO + SITE_MARGIN, axis=(1, 2)) & np.all(
            hi <= WORKSPACE_HI - SITE_MARGIN, axis=(1, 2))

    def _anchor_sites(self, pos, he, up, held, covered) -> list[np.ndarray]:
        """Per world of the batch (``pos``, ``he`` (B, N, 3), ``up``, ``held``, ``covered`` (B,
        N)): the part targets (A, P, 3) of the sites that put a bottom-level part onto an
        upright, uncovered object of its kind lying on the table, inside the workspace, in the
        order part, object, flip."""
        on_table = np.abs(pos[..., 2] - he[..., 2]) <= TABLE_GAP
        anchor_ok = up & ~held & on_table & ~covered
        b, p, n = np.nonzero(anchor_ok[:, None, :] & self._anchor_kind[None])
        f = self._flips[None]
        sites = (pos[b, n, None, :2] - f * self._anchor_off[p, None, :2]).reshape(-1, 2)
        flips = np.broadcast_to(f, (len(b), *self._flips.shape)).reshape(-1, 2)
        targets = self._layout(sites, flips)
        keep = self._inside(targets)
        world = np.repeat(b, len(self._flips))[keep]
        return np.split(targets[keep], np.cumsum(np.bincount(world, minlength=len(pos)))[:-1])

    def _score_sites(self, worlds, pos, he, up, held) -> dict[int, tuple]:
        """Candidate sites of the given worlds and their scores, all worlds scored at once on
        ``self.device``: world -> (anchors, score, covered): the part targets of the world's
        anchor sites (:meth:`_anchor_sites`), the scores of its candidates in the order anchor
        sites then grid sites, and its objects' covered flags. Score = parts in place - 100 x
        blocking objects - objects whose pick would bring a finger pad down onto a planned block
        (a raised, overhanging one such as a brick on two cubes would be knocked off)."""
        out: dict[int, tuple] = {}
        if not worlds:
            return out
        covered = _covered(pos[worlds], he[worlds], held[worlds])
        anchors = dict(zip(worlds, self._anchor_sites(pos[worlds], he[worlds], up[worlds],
                                                      held[worlds], covered), strict=True))
        covered = dict(zip(worlds, covered, strict=True))
        p, n = self.task.nparts, self.nobj
        ncand = len(self._grid_targets) + max((len(a) for a in anchors.values()), default=0)
        per_batch = max(1, PLAN_BATCH_ELEMENTS[self.device.type] // (ncand * p * n))
        t = {"dtype": torch.float64, "device": self.device}
        block_half = self._part_half_t.clone()
        block_half[:, :2] += torch.as_tensor(CLEAR_XY, **t)
        block_half, half = _planes(block_half[:, None, :], -1), \
            _planes(self._part_half_t[:, None, :], -1)  # (3, P, 1)
        for lo in range(0, len(worlds), per_batch):
            ws = worlds[lo: lo + per_batch]
            na = max(len(anchors[w]) for w in ws)
            tgt = self._grid_targets_t.expand(len(ws), -1, -1, -1)
            if na:
                a = np.zeros((len(ws), na, p, 3))
                for i, w in enumerate(ws):
                    a[i, : len(anchors[w])] = anchors[w]
                tgt = torch.cat([torch.as_tensor(a, **t), tgt], dim=1)
            o = _planes(torch.as_tensor(pos[ws], **t)[:, None, None], -1)  # (3, B, 1, 1, N)
            oh = _planes(torch.as_tensor(he[ws], **t)[:, None, None], -1)
            hw = torch.as_tensor(held[ws], device=self.device)
            free = torch.as_tensor(up[ws], device=self.device) & ~hw
            tt = _planes(tgt[..., None, :], -1)  # (3, B, C, P, 1)
            match = _near(tt, o, PLAN_MATCH_XY) & self._kind_match_t & free[:, None, None, :]
            in_place_obj = match.any(dim=2)  # (B, C, N)
            n_in_place = match.any(dim=3).sum(dim=2)
            excl = (in_place_obj | hw[:, None, :])[:, :, None, :]  # (B, C, 1, N)
            n_block = (_intrudes(tt, block_half, o, oh) & ~excl).any(dim=2).sum(dim=2)
            n_pad = (_pad_hits(tt, half, o) & ~excl).any(dim=2).sum(dim=2)
            score = (n_in_place - 100 * n_block - n_pad).cpu().numpy()
            for i, w in enumerate(ws):
                k = len(anchors[w])
                out[w] = anchors[w], np.concatenate([score[i, :k], score[i, na:]]), covered[w]
        return out

    def _choose(self, scored) -> np.ndarray:
        """The part targets (P, 3) of a world's new plan: its best scored candidate site (see
        :meth:`_score_sites`), ties broken by ``rng``."""
        targets, score, _ = scored
        best = np.flatnonzero(score == score.max())
        c = int(self.rng.choice(best))
        return targets[c] if c < len(targets) else self._grid_targets[c - len(targets)]

    def _assign(self, worlds, scored, state, targets, slots) -> None:
        """Give the new plans of ``worlds`` (their ``targets`` chosen) an object slot for every
        part, into ``slots``, and mark them ``planned``: a part already
        in place keeps its object; the others, in build order, take the free object of their
        kind of least cost: the distance to the target [m], + 1 if covered, + 1 if not upright,
        − 10 if held."""
        pos, _, up, held = (x[worlds] for x in state)
        tgt = targets[worlds]
        covered = np.stack([scored[w][2] for w in worlds])
        b = np.arange(len(worlds))
        match = self._match(tgt, pos, up, held, PLAN_MATCH_XY)  # (B, P, N)
        has, first = match.any(axis=2), match.argmax(axis=2)
        out = np.where(has, first, -1)
        used = np.zeros(held.shape, dtype=bool)
        used[np.nonzero(has)[0], first[has]] = True
        for p in self._order:
            todo = out[:, p] < 0
            cost = (np.linalg.norm(pos[..., :2] - tgt[:, p, None, :2], axis=-1) + 1.0 * covered
                    + 1.0 * ~up - 10.0 * held)
            n = np.where(~used & (self._kind == self._part_kind[p]), cost, np.inf).argmin(axis=1)
            out[todo, p] = n[todo]
            used[b[todo], n[todo]] = True
        slots[worlds] = out
        self.planned[worlds] = True

    def _track(self, targets, slots, pos, he, up, held):
        """Adjusted targets (W, P, 3) and in-place flags (W, P) of the plans ``targets``
        (W, P, 3), ``slots`` (W, P) in the states ``pos``, ``he`` (W, N, 3), ``up``, ``held``
        (W, N), part by part in build order.

        A part's target follows the actual positions of its supports (once they are in place),
        and is pushed clear of placed neighbours on its own level that would overlap it.
        """
        targets = targets.copy()
        w = np.arange(len(targets))
        in_place = np.zeros(slots.shape, dtype=bool)
        for i, p in enumerate(self._order):
            t = targets[:, p]  # a view: the pushes below move the target itself
            sup = list(self.task.parts[p].support)
            on = in_place[:, sup].all(axis=1) if sup else None
            if sup and on.any():
                shift = pos[w[on, None], slots[on][:, sup], :2] - targets[on][:, sup, :2]
                t[on, :2] += shift.mean(axis=1)
            for q in self._order[:i]:  # the parts in place before it, in build order
                if not in_place[:, q].any():
                    continue
                o, oh = pos[w, slots[:, q]], he[w, slots[:, q]]
                d = t[:, :2] - o[:, :2]
                need = self._part_half[p, :2] + oh[:, :2] + 0.001 - np.abs(d)
                push = in_place[:, q] & (np.abs(o[:, 2] - t[:, 2]) <= IN_PLACE_Z) & \
                    np.all(need > 0, axis=1)  # overlapping: push along the axis needing least
                ax = np.argmin(need, axis=1)
                step = np.copysign(need[w, ax], np.where(d[w, ax] != 0, d[w, ax], 1.0))
                t[push, ax[push]] += step[push]
            n = slots[:, p]
            d = pos[w, n, :2] - t[:, :2]
            in_place[:, p] = (up[w, n] & ~held[w, n]
                              & (np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) <= IN_PLACE_XY)
                              & (np.abs(pos[w, n, 2] - t[:, 2]) <= IN_PLACE_Z))
        return targets, in_place

    def _occupied(self, targets, slots, in_place, pos, he, held, p):
        """(W, N) bool: foreign objects in the (expanded) volume of part ``p`` (W,) at
        ``targets`` (W, P, 3); the held objects and those in place as parts are not foreign."""
        w = np.arange(len(targets))
        mine = held.copy()
        rows, parts = np.nonzero(in_place)
        mine[rows, slots[rows, parts]] = True
        half = self._part_half[p].copy()
        half[:, :2] += CLEAR_XY
        t = targets[w, p]
        return _intrudes(_planes(t[:, None, :], -1), _planes(half[:, None, :], -1),
                         _planes(pos, -1), _planes(he, -1)) & ~mine

    def _decide(self, targets, slots, in_place, pos, he, held):
        """Each world's next action from its tracked plan (arrays as :meth:`_track`'s, W
        worlds): ``(xy (W, 2), free (W,), half (W, 3), exclude (W,))``, where ``free`` marks the
        worlds that put something down (or, finished, pick at) a free spot for an object of
        half size ``half`` other than ``exclude`` (-1: none) instead of ``xy``.

        Holding the next part's object with its target clear: place it there; holding anything
        else: a free spot; hand empty: pick the highest object occupying the next target, else
        the next part's object; every part in place: a free spot (a no-op pick)."""
        w = np.arange(len(targets))
        todo = ~in_place[:, self._order]
        nxt = self._order[todo.argmax(axis=1)]  # the first part not in place
        building = todo.any(axis=1)
        holding, k = held.any(axis=1), held.argmax(axis=1)  # k: the first held object
        occupied = self._occupied(targets, slots, in_place, pos, he, held, nxt)
        clear = ~occupied.any(axis=1)
        place = holding & building & (slots[w, nxt] == k) & clear
        free = holding & ~place | ~holding & ~building
        top = np.where(occupied, pos[..., 2] + he[..., 2], -np.inf).argmax(axis=1)
        pick = np.where(clear, slots[w, nxt], top)
        xy = np.where(place[:, None], targets[w, nxt, :2], pos[w, pick, :2])
        half = np.where(holding[:, None], self._obj_half[k], 0.015)
        return xy, free, half, np.where(holding, k, -1)

    def _free_spot(self, obj_half, pos, he, held, targets, exclude=-1):
        """A spot for an object of half size ``obj_half`` away from objects and from the site
        of the plan ``targets`` (P, 3)."""
        lo = WORKSPACE_LO + SITE_MARGIN + obj_half[:2]
        hi = WORKSPACE_HI - SITE_MARGIN - obj_half[:2]
        g = self._grid
        g = g[np.all((g >= lo) & (g <= hi), axis=1)]
        others = ~held
        if exclude >= 0:
            others[exclude] = False
        o, oh = pos[others], he[others]
        gap = [np.abs(g[:, None, i] - o[None, :, i]) - (obj_half[i] + oh[None, :, i])
               for i in (0, 1)]
        clear_obj = np.maximum(*gap).min(axis=-1, initial=1.0)  # Chebyshev gap to the nearest
        # along x, also room for the pads when it is picked up again
        need = (max(AWAY_CLEAR, PAD_ZONE_X[1] + PAD_MARGIN - obj_half[0]), AWAY_CLEAR)
        th = self._part_half
        gap = [np.abs(g[:, None, i] - targets[None, :, i]) - (obj_half[i] + th[None, :, i])
               - need[i] for i in (0, 1)]
        clear_site = np.maximum(*gap).min(axis=-1)
        clear_obj = clear_obj - AWAY_CLEAR
        free = (clear_obj >= 0) & (clear_site >= 0)
        if free.any():
            cand = np.flatnonzero(free)
            return g[int(self.rng.choice(cand))]
        return g[int(np.argmax(np.minimum(clear_obj, clear_site)))]


class CubesDataPolicy:
    """The paper's Cubes data policy (see the module docstring).

    After each ``act``, ``last_mode`` (W,) holds 0 for a random coordinate, 1 for a pick of an
    uncovered cube, 2 for a place on a cube, and ``last_target`` (W,) the targeted slot or -1.
    """

    MODE_RANDOM, MODE_PICK, MODE_PLACE = 0, 1, 2

    def __init__(
        self,
        task: Task | None,
        kinds,
        nworld: int,
        rng: np.random.Generator,
        p_structured: float = 0.7,
        noise_std: float = 0.01,
    ):
        self.task = task
        self.kinds = tuple(kinds)
        self.nworld = int(nworld)
        self.rng = rng
        self.p_structured = p_structured
        self.noise_std = noise_std
        self.last_mode = np.zeros(self.nworld, dtype=np.int64)
        self.last_target = -np.ones(self.nworld, dtype=np.int64)

    def reset(self, mask: np.ndarray | None = None) -> None:
        pass

    def act(self, pos: np.ndarray, quat: np.ndarray, held: np.ndarray) -> np.ndarray:
        pos = np.asarray(pos, dtype=np.float64)
        held = np.asarray(held, dtype=bool)
        he = world_half_extents(self.kinds, quat)
        structured = self.rng.random(self.nworld) < self.p_structured
        out = _uniform(self.rng, self.nworld)
        holding = held.any(axis=1)
        # candidates: any object not held (a place), else any uncovered one (a pick)
        cand = np.where(holding[:, None], ~held, ~_covered(pos, he, held))
        count = cand.sum(axis=1)
        ok = structured & (count > 0)
        # one draw per acting world, in world order: the same stream as a per-world choice
        k = self.rng.integers(0, count[ok])
        n = np.argmax(np.cumsum(cand[ok], axis=1) > k[:, None], axis=1)  # the k-th candidate
        out[ok] = pos[ok, n, :2]
        self.last_mode[:] = np.where(ok, np.where(holding, self.MODE_PLACE, self.MODE_PICK),
                                     self.MODE_RANDOM)
        self.last_target[:] = -1
        self.last_target[ok] = n
        out = out + self.rng.normal(0.0, self.noise_std, size=out.shape)
        return np.clip(out, WORKSPACE_LO, WORKSPACE_HI)


class ShapesDataPolicy:
    """Shapes data policy: the task's optimal expert with 80 %, random actions otherwise."""

    def __init__(
        self,
        task: Task,
        kinds,
        nworld: int,
        rng: np.random.Generator,
        p_expert: float = 0.8,
        p_pick_object: float = 0.5,
        device: str | torch.device = "cpu",
    ):
        self.task = task
        self.kinds = tuple(kinds)
        self.nworld = int(nworld)
        self.rng = rng
        self.p_expert = p_expert
        self.p_pick_object = p_pick_object
        self.expert = OptimalExpert(task, kinds, nworld, rng, device)

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.expert.reset(mask)

    def act(self, pos: np.ndarray, quat: np.ndarray, held: np.ndarray) -> np.ndarray:
        pos = np.asarray(pos, dtype=np.float64)
        held = np.asarray(held, dtype=bool)
        out = self.expert.act(pos, quat, held)
        noisy = self.rng.random(self.nworld) >= self.p_expert
        pick_obj = self.rng.random(self.nworld) < self.p_pick_object
        rand = _uniform(self.rng, self.nworld)
        for w in np.flatnonzero(noisy):
            if not held[w].any() and pick_obj[w]:
                n = int(self.rng.integers(len(self.kinds)))
                out[w] = pos[w, n, :2]
            else:
                out[w] = rand[w]
        out = np.clip(out, WORKSPACE_LO, WORKSPACE_HI)
        self.expert.record_actions(out)
        return out


class RandomPolicy:
    """Uniformly random workspace coordinates."""

    def __init__(self, task: Task | None, kinds, nworld: int, rng: np.random.Generator):
        self.task = task
        self.kinds = tuple(kinds)
        self.nworld = int(nworld)
        self.rng = rng

    def reset(self, mask: np.ndarray | None = None) -> None:
        pass

    def act(self, pos: np.ndarray, quat: np.ndarray, held: np.ndarray) -> np.ndarray:
        return _uniform(self.rng, self.nworld)


POLICIES = ("optimal", "data", "random")


def make_policy(name: str, task: Task, kinds, nworld: int, rng: np.random.Generator,
                device: str | torch.device = "cpu") -> Policy:
    """Build a policy: 'optimal', 'data' (Cubes or Shapes flavour by ``task.env``), 'random'.

    ``device`` is where the optimal expert scores candidate sites (the env's device scores
    thousands of worlds' sites at once on a GPU)."""
    if name == "optimal":
        return OptimalExpert(task, kinds, nworld, rng, device)
    if name == "data":
        if task.env == "cubes":
            return CubesDataPolicy(task, kinds, nworld, rng)
        return ShapesDataPolicy(task, kinds, nworld, rng, device=device)
    if name == "random":
        return RandomPolicy(task, kinds, nworld, rng)
    raise ValueError(f"unknown policy {name!r}; valid: {', '.join(POLICIES)}")
