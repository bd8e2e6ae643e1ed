"""Train an ensemble of FWMs (``fwm train``): Ray workers, each a vectorised group of members.

A run trains ``ensemble`` members, split into contiguous *groups* (one per worker at the start
of the run). Each group is one :class:`training.ensemble.VectorizedEnsemble` trained by one
job of :func:`cluster.driver.run_jobs` (in this process for one worker, else on Ray workers; on
a GPU cluster the workers share GPUs in fractions when there are more workers than GPUs). The
loop of one group (:func:`train_group`: :func:`setup_group`, then :func:`contrastive_epoch` and
:func:`end_epoch` per epoch, then :func:`heads_epoch` and :func:`end_epoch`):

1. **Contrastive training** for ``epochs`` epochs (paper: Adam, lr 5e-5, batch 256, 200
   epochs; ``lr_schedule`` and ``warmup_steps`` shape the rate over the contrastive steps,
   :func:`training.optim.scheduled_lr`): member m has seed ``seed · 10000 + m``, which
   initialises its weights (:func:`training.model.build_model`), shuffles its batches
   (:func:`training.ensemble.member_batch_indices` with the epoch) and draws its negatives
   (a batch permutation from its own ``torch.Generator`` per epoch). The group's loss is the
   sum of the members' losses, so one Adam equals M separate Adams and the group computes
   exactly what M separately trained members would (tested). After every epoch: held-out
   evaluation, TensorBoard summaries, an atomic checkpoint.
2. **Heads on the frozen model** for ``heads_epochs`` epochs (paper: the position decoder, an
   MLP with two hidden layers, 5 epochs): the in-hand classifier j_ψ (BCE) and the position
   decoder (MSE) are trained on latents of the frozen model in eval mode (BatchNorm running
   statistics), with their own Adam (``heads_lr``). Both read the latents of the current and
   the next frame of every transition.

Held-out data: ``val_fraction`` of the episodes (chosen with the run seed, the same for every
member) are kept out of training; every epoch each member logs its held-out loss and its
one-step ranking Hits@1 / MRR (the true next state among the ``eval_batch`` next states of
the chunk, ranked by the distance to the prediction), and after the heads phase its held-out
position RMSE (cm) and in-hand accuracy.

Outputs in ``RUN/``: ``config.json`` (resolved run config, model config, member seeds and
groups, dataset identity), ``checkpoints/group_GGG.pt`` (:mod:`training.checkpoint`),
``tensorboard/member_MMM/`` (per member: ``losses/*``, ``eval/*``, ``charts/learning_rate``,
``charts/samples_per_s`` — transitions per second of that member — and ``data/object_crops``
images) and ``summary.json``. Progress goes to the driver's bar through
:func:`cluster.driver.report_progress`, in member-epochs.

``resume`` continues from the last completed epoch of every group; data order, negatives and
optimiser state are restored, so an interrupted and resumed CPU run equals an uninterrupted
one (tested). A worker that dies is re-run on a fresh Ray worker and resumes from its
checkpoint. For testing that path, ``FWM_FAULT_EXIT=G:E`` makes group G's worker exit hard
(``os._exit``) right after writing its epoch-E checkpoint, once per run directory.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

from cluster.driver import (
    WorkerPlan,
    WorkerSpec,
    check_device,
    plan_workers,
    report_progress,
    run_jobs,
)
from cluster.runtime import shutdown_ray
from dataset.fileio import atomic_write_text
from dataset.format import (
    Dataset,
    DatasetError,
    Frames,
    TransitionBatch,
    normalize_action,
    open_dataset,
)
from sim.config import (
    check_choice,
    check_choices,
    check_min,
    describe_mismatch,
    option,
    require,
    resume_mismatch,
)
from training.checkpoint import (
    canonical,
    group_checkpoint_path,
    load_checkpoint,
    save_checkpoint,
)
from training.ensemble import VectorizedEnsemble, member_batch_indices
from training.loss import in_hand_loss, position_loss
from training.metrics import squared_position_error
from training.model import ModelConfig
from training.model import default_config as default_model_config
from training.optim import LEARNING_RATE, LR_SCHEDULES, make_optimizer, scheduled_lr
from training.precision import PRECISIONS, arithmetic

ABLATIONS: dict[str, dict[str, Any]] = {
    "fwm": {},
    "fwm_ae": {"loss": "ae"},
    "no_edge_actions": {"edge_actions": False},
    "one_gnn_layer": {"num_layers": 1},
    "no_rgb": {"use_rgb": False},
    "no_coordinates": {"use_coords": False},
    "no_factorization": {"factored": False},
}
"""``--ablation`` name → :class:`training.model.ModelConfig` overrides (Table 2 of the paper)."""

ABLATION_LABELS: dict[str, str] = {
    "fwm": "FWM (ours)",
    "fwm_ae": "FWM-AE",
    "no_edge_actions": "- No Edge Actions",
    "one_gnn_layer": "- 1 GNN Layer",
    "no_rgb": "- No RGB",
    "no_coordinates": "- No Coordinates",
    "no_factorization": "- No Factorization",
}
"""How the paper's Table 2 names each configuration."""

MEMBER_SEED_STRIDE = 10_000
"""Member m of a run with seed s is seeded ``s · MEMBER_SEED_STRIDE + m``."""

FAULT_ENV = "FWM_FAULT_EXIT"
"""``G:E``: group G's worker calls ``os._exit`` after its epoch-E checkpoint (once per run)."""

RESUME_FREE = ("epochs", "heads_epochs", "workers", "device", "address", "out", "resume",
               "overwrite", "log_every", "max_retries", "progress")
"""TrainConfig fields that may change when a run is resumed (they say how long and where it
runs, not what it makes); all others must match (:func:`sim.config.resume_mismatch`)."""


@dataclass
class TrainConfig:
    """One ``fwm train`` run."""

    data: str | None = option(None, help="transitions dataset directory (fwm collect); "
                              "required for a new run")
    out: str = option("runs/train", help="run directory (empty or new; with --resume the run "
                      "to continue)")
    ensemble: int = option(1, help="members to train")
    workers: int = option(1, help="worker groups of a new run, each training its members "
                          "vectorised; 1: in this process, more: Ray workers")
    epochs: int = option(200, help="training epochs")
    batch_size: int = option(256, help="transitions per member and step")
    lr: float = option(LEARNING_RATE, help="Adam learning rate (the peak one with a schedule)")
    lr_schedule: str = option("constant", choices=LR_SCHEDULES,
                              help="learning rate over the contrastive steps: constant (paper) "
                              "or cosine decay to 0 at the last epoch")
    warmup_steps: int = option(0, help="contrastive steps of linear learning-rate warm-up")
    seed: int = option(0, help=f"run seed; member m gets seed*{MEMBER_SEED_STRIDE}+m")
    device: str = option("cpu", help="cpu or cuda (each Ray worker gets its GPU or an equal "
                         "GPU fraction); cuda:N with one worker")
    address: str | None = option(None, help="Ray cluster to join; none: RAY_ADDRESS, else an "
                                 "embedded Ray when --workers > 1")
    ablation: str = option("fwm", help="model variant of the paper's Table 2",
                           choices=tuple(ABLATIONS))
    model: dict[str, Any] = option(help="extra training.model.ModelConfig overrides, e.g. "
                                   "{'latent_dim': 16}", default_factory=dict, cli=False)
    heads_epochs: int = option(5, help="epochs of the position decoder and in-hand classifier "
                               "on the frozen model")
    heads_lr: float = option(1e-3, help="Adam learning rate of the heads", cli=False)
    val_fraction: float = option(0.05, help="fraction of episodes held out for evaluation "
                                 "during training (at least one if > 0)")
    eval_batch: int = option(256, help="chunk of the held-out evaluation (also the candidate "
                             "set of its one-step ranking)", cli=False)
    eval_max: int = option(1024, help="held-out transitions evaluated after each epoch",
                           cli=False)
    log_every: int = option(50, help="optimiser steps between TensorBoard scalars")
    dtype: str = option("float32", help="float64 for exact comparisons",
                        choices=("float32", "float64"))
    precision: str = option("fp32", choices=PRECISIONS,
                            help="arithmetic of the training step (training/precision.py)")
    compile: bool = option(False, help="torch.compile the loss, forward and backward (same "
                           "results up to float rounding; the first step compiles)")
    max_retries: int = option(3, help="re-runs of a group whose Ray worker died", cli=False)
    resume: bool = option(False, help="continue the run in --out (options left out are the "
                          "run's)")
    overwrite: bool = option(False, help="replace a run in --out")
    progress: bool = option(True, help="show a progress bar", cli=False)


def default_config(**overrides: Any) -> TrainConfig:
    """The paper's training setup (Adam 5e-5, batch 256, 200 epochs, 5 decoder epochs)."""
    return TrainConfig(**overrides)


MODEL_OPTIONS = ("latent_dim", "hidden_dim")
"""The integer :class:`training.model.ModelConfig` options of ``fwm train`` (each at least 1)."""


def validate(cfg: TrainConfig) -> None:
    """Raise :class:`sim.config.ConfigError` for settings that cannot work (before any work)."""
    check_choices(cfg)
    for name in ("ensemble", "workers", "epochs", "batch_size", "eval_batch", "eval_max",
                 "log_every"):
        check_min(name, getattr(cfg, name), 1)
    check_min("heads_epochs", cfg.heads_epochs, 0)
    check_min("warmup_steps", cfg.warmup_steps, 0)
    check_min("max_retries", cfg.max_retries, 0)
    require(cfg.lr > 0 and cfg.heads_lr > 0, f"lr must be > 0, got {cfg.lr}, {cfg.heads_lr}")
    require(0 <= cfg.val_fraction < 1, f"val_fraction must be in [0, 1), got {cfg.val_fraction}")
    require(not (cfg.resume and cfg.overwrite), "resume and overwrite exclude each other")
    require(cfg.precision == "fp32" or cfg.dtype == "float32",
            f"precision {cfg.precision} needs dtype float32, not {cfg.dtype}")
    require(bool(cfg.data), "data is required: the transitions dataset to train on")
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(cfg.model) - known)
    require(not unknown, f"unknown model settings {unknown}")
    for name in MODEL_OPTIONS:
        if name in cfg.model:
            check_min(name, cfg.model[name], 1)
    if "margin" in cfg.model:
        require(cfg.model["margin"] > 0, f"margin must be > 0, got {cfg.model['margin']}")
    check_device(cfg.device)


def member_seed(seed: int, member: int) -> int:
    """The seed of member ``member`` of a run with seed ``seed``."""
    if not 0 <= member < MEMBER_SEED_STRIDE:
        raise ValueError(f"member index must be in [0, {MEMBER_SEED_STRIDE})")
    return seed * MEMBER_SEED_STRIDE + member


def split_groups(members: int, workers: int) -> list[list[int]]:
    """Contiguous, near-equal groups of member indices, one per worker (none empty)."""
    return [a.tolist() for a in np.array_split(np.arange(members), min(workers, members))]


def resumed_run_config(cfg: TrainConfig) -> dict[str, Any]:
    """``config.json`` of the run ``cfg`` resumes; ``{}`` for a new run or one not written yet."""
    path = Path(cfg.out) / "config.json"
    return json.loads(path.read_text()) if cfg.resume and path.is_file() else {}


def resolve_model_config(cfg: TrainConfig, num_objects: int) -> ModelConfig:
    """The model of ``cfg``: the ablation's switches plus the ``cfg.model`` overrides. A resumed
    run starts from its own model (``config.json``), so that a default changed since it was
    written (the margin, 2026-12-18) leaves it resumable; ``cfg.model`` still overrides it."""
    check_choice("ablation", cfg.ablation, ABLATIONS)
    own = resumed_run_config(cfg).get("model_config", {})
    over = {**ABLATIONS[cfg.ablation], **own, **cfg.model}
    if not over.get("factored", True):
        over.setdefault("num_objects", num_objects)
    return default_model_config(**over)


def stream_generator(seed: int, epoch: int, stream: str) -> torch.Generator:
    """A CPU generator for one purpose (``stream``) of one member seed in one epoch."""
    digest = hashlib.sha256(f"{seed}:{epoch}:{stream}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") >> 1)


def split_transitions(episode_of_transition: torch.Tensor, val_fraction: float, seed: int,
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Training and held-out transitions (indices into ``Frames.transition_index``), by episode.

    ``episode_of_transition`` is the episode id of every transition. ``round(val_fraction ·
    episodes)`` episodes (at least one if ``val_fraction > 0``, never all) are held out, chosen
    with ``seed``.
    """
    ep_of_t = episode_of_transition.cpu()
    episodes = torch.unique(ep_of_t)
    n = len(episodes)
    n_val = 0 if val_fraction <= 0 or n < 2 else min(n - 1, max(1, round(val_fraction * n)))
    perm = torch.randperm(n, generator=stream_generator(seed, 0, "validation"))
    held_out = torch.isin(ep_of_t, episodes[perm[:n_val]])
    all_t = torch.arange(len(ep_of_t))
    return all_t[~held_out], all_t[held_out]


def dataset_episode_of_transition(ds: Dataset) -> torch.Tensor:
    """The episode id of every transition of ``ds``, read from the shards' small arrays only."""
    parts = [ds.read_shard(int(s["index"]), ("episode", "done")) for s in ds.shards]
    episode = np.concatenate([p["episode"] for p in parts])
    done = np.concatenate([p["done"] for p in parts])
    return torch.from_numpy(episode[~done])


def member_batch(frames: Frames, idx: torch.Tensor, dtype: torch.dtype) -> TransitionBatch:
    """Transitions ``idx (M, B)`` as one :class:`TransitionBatch` with fields ``(M, B, ...)``."""
    m, b = idx.shape
    tb = frames.transition_batch(idx.reshape(-1))
    out = {}
    for f in dataclasses.fields(tb):
        t = getattr(tb, f.name)
        t = t.reshape(m, b, *t.shape[1:])
        out[f.name] = t.to(dtype) if t.is_floating_point() else t
    return TransitionBatch(**out)


LATER_IDENTITY = ("lr_schedule", "warmup_steps")
"""Identity settings added after checkpoints were first written: they enter a run's identity
only when not at their default, so a run from before them (which trained with the default)
still resumes."""


def run_identity(cfg: TrainConfig, model_cfg: ModelConfig, manifest: dict) -> dict[str, Any]:
    """What a checkpoint must share with the run that resumes it."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    return canonical({
        "model_config": asdict(model_cfg), "batch_size": cfg.batch_size, "lr": cfg.lr,
        "heads_lr": cfg.heads_lr, "seed": cfg.seed, "dtype": cfg.dtype,
        "val_fraction": cfg.val_fraction,
        "data_shards": [s["sha256"] for s in manifest["shards"]],
        **{k: getattr(cfg, k) for k in LATER_IDENTITY if getattr(cfg, k) != defaults[k]},
    })


def crops_image(obs: torch.Tensor, scale: int = 4) -> torch.Tensor:
    """``(K, 14, S, S)`` object images → ``(3, 2·S·scale, K·S·scale)``: RGB of view 0 on top,
    view 1 below, objects left to right (a TensorBoard image summary)."""
    views = torch.stack([obs[:, 0:3], obs[:, 7:10]])  # (2, K, 3, S, S)
    img = views.permute(2, 0, 3, 1, 4).flatten(3, 4).flatten(1, 2)  # (3, 2S, K·S)
    img = img.repeat_interleave(scale, 1).repeat_interleave(scale, 2)
    return img.float().clamp(0, 1).cpu()


POSITION_IMAGE_TRANSITIONS = 4
"""Held-out transitions drawn in the decoded-vs-true positions image of every heads epoch."""


def positions_image(decoded: torch.Tensor, true: torch.Tensor, size: int = 160) -> torch.Tensor:
    """Decoded vs true block positions ``(N, K, 3)`` [m], top down: one ``size``-pixel panel
    of the workspace per state, left to right; a true position is a filled disc, its decoding a
    cross joined to it by a line, one colour per object slot. ``(3, size, N·size)`` in [0, 1]
    (a TensorBoard image summary)."""
    import cv2

    n, k = true.shape[:2]
    img = np.full((size, n * size, 3), 255, np.uint8)
    palette = (np.array([[i * 0.618 % 1.0, 0.8, 0.9] for i in range(k)]) * [180, 255, 255])
    colours = cv2.cvtColor(palette.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].tolist()

    def pixel(p: torch.Tensor, panel: int) -> tuple[int, int]:
        u, v = ((normalize_action(p[:2].double()) + 1.0) * 0.5 * (size - 1)).tolist()
        return int(round(panel * size + u)), int(round((size - 1) - v))

    for i in range(n):
        cv2.rectangle(img, (i * size, 0), (i * size + size - 1, size - 1), (160, 160, 160), 1)
        for j in range(k):
            t, d = pixel(true[i, j].cpu(), i), pixel(decoded[i, j].cpu(), i)
            cv2.line(img, t, d, colours[j], 1)
            cv2.circle(img, t, 4, colours[j], -1)
            cv2.drawMarker(img, d, colours[j], cv2.MARKER_CROSS, 9, 2)
    return torch.from_numpy(img).permute(2, 0, 1).float() / 255.0


def eval_negatives(n: int, seed: int = 0) -> torch.Tensor:
    """A random cyclic derangement of ``range(n)`` (n >= 2): ``perm[o[j]] = o[j + 1]`` for a
    seeded random order ``o``, so no transition is its own negative."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    perm = torch.empty(n, dtype=torch.long)
    perm[order] = torch.roll(order, -1)
    return perm


SAME_STATE_M = 0.001
"""Two next states are the same state when every block lies within this distance [m] of its
counterpart and the same blocks are in hand (:func:`same_states`)."""


def same_states(positions: torch.Tensor, in_hand: torch.Tensor) -> torch.Tensor:
    """``(n, n)`` bool: whether states ``i`` and ``j`` (block ``positions (n, K, 3)`` [m],
    ``in_hand (n, K)``) are the same state. A failed pick leaves the state as it was, so in a
    held-out episode consecutive failed picks share their next state."""
    apart = (positions[:, None] - positions[None]).norm(dim=-1).amax(-1)
    return (apart <= SAME_STATE_M) & (in_hand[:, None] == in_hand[None]).all(-1)


@torch.no_grad()
def evaluate_transitions(ens: VectorizedEnsemble, frames: Frames, idx: torch.Tensor,
                         cfg: TrainConfig, heads: bool) -> list[dict[str, float]]:
    """Per-member numbers on transitions ``idx`` (eval mode): loss terms, one-step ranking.

    The loss draws each transition's negative from another transition of the chunk by a fixed
    random cycle (seeded, so every epoch and member sees the same negatives; never itself, and
    not simply its neighbour, which in episode order is nearly the same state). The one-step
    ranking
    ranks the true next latent among the chunk's next latents by squared Euclidean distance to
    the prediction (ties count against it); candidates that are the true next state itself
    (:func:`same_states`: e.g. the next state of a failed pick right before a failed pick)
    are left out, since no model can rank a state above itself. With ``heads`` also the
    position RMSE [cm] and the in-hand accuracy over both frames of every transition.
    """
    dtype = next(ens.parameters()).dtype
    was_training = ens.training
    ens.eval()
    m = ens.num_members
    sums: dict[str, torch.Tensor] = {}
    n_total = 0
    for s in range(0, len(idx), cfg.eval_batch):
        chunk = idx[s : s + cfg.eval_batch]
        n = len(chunk)
        tb = member_batch(frames, chunk.unsqueeze(0).expand(m, -1), dtype)
        perm = eval_negatives(n, seed=s).to(tb.obs.device).expand(m, -1)
        loss, terms = ens.loss(tb.obs, tb.action, tb.next_obs, perm=perm)
        z_both = ens.encode(torch.cat([tb.obs, tb.next_obs], dim=1))
        z, z_next = z_both.split([n, n], dim=1)
        z_pred = ens.transition(z, tb.action)
        d = torch.cdist(z_pred.flatten(-2), z_next.flatten(-2),
                        compute_mode="donot_use_mm_for_euclid_dist").pow(2)  # (M, n, n)
        own = d.diagonal(dim1=-2, dim2=-1)
        same = same_states(tb.next_positions[0], tb.next_in_hand[0])  # members share chunks
        ranks = 1 + ((d <= own[..., None]) & ~same).sum(-1).double()  # 1 + others as near
        vals = {"loss": loss * n, **{k: v * n for k, v in terms.items()},
                "hits_at_1": (ranks == 1).double().sum(-1), "mrr": (1.0 / ranks).sum(-1)}
        if heads:
            pos = ens.decode_position(z_both)
            target = torch.cat([tb.positions, tb.next_positions], dim=1)
            held = torch.cat([tb.in_hand, tb.next_in_hand], dim=1)
            sq = squared_position_error(pos, target)  # (M, 2n, K) m²
            acc = ((ens.in_hand_logits(z_both) > 0) == held).double()
            vals["position_sq_m2"] = sq.double().mean((-2, -1)) * n
            vals["in_hand_accuracy"] = acc.mean((-2, -1)) * n
        for k, v in vals.items():
            sums[k] = sums.get(k, 0.0) + v.double().cpu()
        n_total += n
    ens.train(was_training)
    out = []
    for i in range(m):
        row = {k: float(v[i]) / n_total for k, v in sums.items()}
        if heads:
            row["position_rmse_cm"] = 100.0 * math.sqrt(row.pop("position_sq_m2"))
        out.append(row)
    return out


def loss_function(ens: VectorizedEnsemble, compile: bool = False,
                  mode: str | None = None) -> Callable:
    """``ens.loss``, or its :func:`torch.compile` (forward and backward; one graph per batch
    shape; ``mode`` as torch.compile's, e.g. ``"reduce-overhead"`` for CUDA graphs, whose
    outputs a later step overwrites) where ``compile`` asks: what :func:`train_step` calls."""
    return torch.compile(ens.loss, dynamic=False, mode=mode) if compile else ens.loss


def train_step(ens: VectorizedEnsemble, opt: torch.optim.Optimizer, batch: TransitionBatch,
               perm: torch.Tensor, precision: str = "fp32", loss_fn: Callable | None = None,
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One optimiser step of every member: ``batch`` fields ``(M, B, ...)``, negatives' batch
    permutations ``perm (M, B)``, forward pass in ``precision``
    (:data:`training.precision.PRECISIONS`) through ``loss_fn`` (default ``ens.loss``; e.g.
    :func:`loss_function`'s compiled one). Returns the detached per-member losses and loss terms."""
    with arithmetic(precision, batch.obs.device):
        loss, terms = (loss_fn or ens.loss)(batch.obs, batch.action, batch.next_obs, perm=perm)
    if precision != "fp32":  # the loss in float32 whatever autocast computed it in
        loss, terms = loss.float(), {k: v.float() for k, v in terms.items()}
    opt.zero_grad(set_to_none=True)
    loss.sum().backward()
    opt.step()
    return loss.detach(), terms


def _maybe_inject_fault(run: Path, group: int, epoch: int) -> None:
    """The :data:`FAULT_ENV` test hook: exit hard once, right after a checkpoint."""
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    g, e = (int(x) for x in spec.split(":"))
    marker = run / "checkpoints" / f".fault-injected-group_{group:03d}"
    if (g, e) == (group, epoch) and not marker.exists():
        marker.touch()
        os._exit(86)


@dataclass
class GroupRun:
    """The state of one group's training: its data, model, optimisers, counters and loggers."""

    cfg: TrainConfig
    group: int
    members: list[int]
    seeds: list[int]
    identity: dict[str, Any]
    """What its checkpoint must share with a run that resumes it."""
    frames: Frames
    train_t: torch.Tensor
    """Training transitions (indices into ``frames.transition_index``)."""
    val_t: torch.Tensor
    eval_t: torch.Tensor
    """The held-out transitions evaluated after every epoch (training ones if none)."""
    ens: VectorizedEnsemble
    opt: torch.optim.Optimizer
    heads_opt: torch.optim.Optimizer
    epoch: int = 0
    heads_epoch: int = 0
    step: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    writers: list[SummaryWriter] = field(default_factory=list)
    samples: int = 0
    """Member-samples trained in this process (for the throughput)."""

    @property
    def dtype(self) -> torch.dtype:
        return next(self.ens.parameters()).dtype

    @functools.cached_property
    def loss_fn(self) -> Callable:
        """The loss the steps call (:func:`loss_function`; every batch has the same shape, so
        a compiled one needs one graph for the run)."""
        return loss_function(self.ens, self.cfg.compile)

    @property
    def n_batches(self) -> int:
        return len(self.train_t) // self.cfg.batch_size

    @property
    def checkpoint(self) -> Path:
        return group_checkpoint_path(self.cfg.out, self.group)

    def log(self, prefix: str, rows: list[dict[str, float]]) -> None:
        """One TensorBoard scalar per member and key of ``rows`` at the current step."""
        for w, row in zip(self.writers, rows, strict=True):
            for k, v in row.items():
                w.add_scalar(f"{prefix}/{k}", v, self.step)

    def save(self) -> None:
        """Flush the summaries and write the checkpoint (atomically)."""
        for w in self.writers:
            w.flush()
        save_checkpoint(self.checkpoint, {
            "identity": json.dumps(self.identity, sort_keys=True), "members": self.members,
            "seeds": self.seeds, "epoch": self.epoch, "heads_epoch": self.heads_epoch,
            "step": self.step, "model": self.ens.state_dict(), "optimizer": self.opt.state_dict(),
            "heads_optimizer": self.heads_opt.state_dict(), "history": self.history})


def _head_parameters(ens: VectorizedEnsemble) -> list[torch.nn.Parameter]:
    return [*ens.net.in_hand.parameters(), *ens.net.position_decoder.parameters()]


def setup_group(cfg: TrainConfig, group: int, members: list[int], device: str | None = None,
                ) -> GroupRun:
    """Data, model and optimisers of one group, resumed from its checkpoint if there is one;
    TensorBoard writers that drop what came after the checkpoint."""
    dev = torch.device(device or cfg.device)
    ds = open_dataset(cfg.data, verify=False)
    frames = ds.load_frames(dev)
    train_t, val_t = split_transitions(frames.episode[frames.transition_index],
                                       cfg.val_fraction, cfg.seed)
    require(len(train_t) >= cfg.batch_size, f"{len(train_t)} training transitions are fewer "
            f"than one batch of {cfg.batch_size}; lower the batch size or collect more data")
    model_cfg = resolve_model_config(cfg, ds.nobj)
    seeds = [member_seed(cfg.seed, m) for m in members]
    ens = VectorizedEnsemble(model_cfg, seeds).to(device=dev, dtype=getattr(torch, cfg.dtype))
    heads = _head_parameters(ens)
    head_ids = {id(p) for p in heads}
    g = GroupRun(
        cfg=cfg, group=group, members=members, seeds=seeds,
        identity={**run_identity(cfg, model_cfg, ds.manifest), "members": members,
                  "seeds": seeds},
        frames=frames, train_t=train_t, val_t=val_t,
        eval_t=(val_t if len(val_t) else train_t)[: cfg.eval_max], ens=ens.train(),
        opt=make_optimizer([p for p in ens.parameters() if id(p) not in head_ids], lr=cfg.lr),
        heads_opt=make_optimizer(heads, lr=cfg.heads_lr))
    if g.checkpoint.exists():
        _resume_group(g, dev)
    g.writers = [SummaryWriter(str(Path(cfg.out) / "tensorboard" / f"member_{m:03d}"),
                               purge_step=g.step + 1 if g.step else None) for m in members]
    return g


def _resume_group(g: GroupRun, dev: torch.device) -> None:
    """Continue ``g`` from its checkpoint. Resumed with more epochs after the heads phase, the
    heads are trained anew afterwards from their initial weights, as a run of this many
    epochs does."""
    state = load_checkpoint(g.checkpoint, g.identity, map_location=dev)
    g.ens.load_state_dict(state["model"])
    g.opt.load_state_dict(state["optimizer"])
    g.heads_opt.load_state_dict(state["heads_optimizer"])
    g.epoch, g.heads_epoch, g.step = state["epoch"], state["heads_epoch"], state["step"]
    g.history = list(state["history"])
    if g.epoch < g.cfg.epochs and g.heads_epoch > 0:
        fresh = VectorizedEnsemble(g.ens.config, g.seeds).to(device=dev, dtype=g.dtype)
        g.ens.net.in_hand.load_state_dict(fresh.net.in_hand.state_dict())
        g.ens.net.position_decoder.load_state_dict(fresh.net.position_decoder.state_dict())
        g.heads_opt = make_optimizer(_head_parameters(g.ens), lr=g.cfg.heads_lr)
        g.heads_epoch = 0


def _schedule_lr(g: GroupRun, step: int) -> None:
    """Set the contrastive optimiser's rate for contrastive step ``step`` of the run (the
    horizon is the configured epochs, so resuming with more epochs stretches a cosine)."""
    cfg = g.cfg
    lr = scheduled_lr(cfg.lr, cfg.lr_schedule, step, cfg.epochs * g.n_batches, cfg.warmup_steps)
    for group in g.opt.param_groups:
        group["lr"] = lr


def contrastive_epoch(g: GroupRun) -> None:
    """One epoch of contrastive (or FWM-AE) training of the whole model: every member its own
    shuffle and negatives; loss and throughput summaries every ``log_every`` steps."""
    cfg, bsz, members = g.cfg, g.cfg.batch_size, len(g.members)
    g.ens.train()
    idx = member_batch_indices(len(g.train_t), bsz, g.seeds, epoch=g.epoch)  # (M, nb, B)
    negatives = [stream_generator(s, g.epoch, "negatives") for s in g.seeds]
    sums: dict[str, torch.Tensor] = {}
    n_sum, t_log = 0, time.perf_counter()
    for b in range(g.n_batches):
        batch = member_batch(g.frames, g.train_t[idx[:, b]], g.dtype)
        perm = torch.stack([torch.randperm(bsz, generator=n) for n in negatives])
        _schedule_lr(g, g.epoch * g.n_batches + b)
        loss, terms = train_step(g.ens, g.opt, batch, perm.to(batch.obs.device), cfg.precision,
                                 g.loss_fn)
        g.step += 1
        g.samples += bsz * members
        for k, v in {"total": loss, **terms}.items():
            sums[k] = sums.get(k, 0.0) + v
        n_sum += 1
        if b == 0:
            for w, obs in zip(g.writers, batch.obs[:, 0], strict=True):
                w.add_image("data/object_crops", crops_image(obs), g.step)
        if n_sum == cfg.log_every or b == g.n_batches - 1:
            rate = n_sum * bsz / (time.perf_counter() - t_log)
            g.log("losses", [{k: float(v[i]) / n_sum for k, v in sums.items()}
                             for i in range(members)])
            g.log("charts", [{"learning_rate": g.opt.param_groups[0]["lr"],
                              "samples_per_s": rate}] * members)
            sums, n_sum, t_log = {}, 0, time.perf_counter()
        report_progress(members / g.n_batches)


def heads_epoch(g: GroupRun) -> None:
    """One epoch of the in-hand classifier (BCE) and the position decoder (MSE, cm²) on the
    latents of both frames of every transition, the model frozen in eval mode."""
    cfg, bsz, members = g.cfg, g.cfg.batch_size, len(g.members)
    g.ens.eval()
    order = torch.stack([torch.randperm(len(g.train_t),
                                        generator=stream_generator(s, g.heads_epoch, "heads"))
                         for s in g.seeds])
    for b in range(g.n_batches):
        batch = member_batch(g.frames, g.train_t[order[:, b * bsz : (b + 1) * bsz]], g.dtype)
        with torch.no_grad():
            z = g.ens.encode(torch.cat([batch.obs, batch.next_obs], dim=1))
        held = torch.cat([batch.in_hand, batch.next_in_hand], dim=1)
        target = torch.cat([batch.positions, batch.next_positions], dim=1)
        bce = in_hand_loss(g.ens.in_hand_logits(z), held)
        mse_cm2 = position_loss(g.ens.decode_position(z), target) * 1e4
        g.heads_opt.zero_grad(set_to_none=True)
        (bce + mse_cm2).sum().backward()
        g.heads_opt.step()
        g.step += 1
        if b % cfg.log_every == 0 or b == g.n_batches - 1:
            g.log("losses", [{"in_hand_bce": float(bce[i].detach()),
                              "position_mse_cm2": float(mse_cm2[i].detach())}
                             for i in range(members)])
        report_progress(members / g.n_batches)


@torch.no_grad()
def log_positions_image(g: GroupRun) -> None:
    """Every member's decoded vs true positions on the first held-out transitions' states."""
    m = len(g.members)
    idx = g.eval_t[:POSITION_IMAGE_TRANSITIONS]
    batch = member_batch(g.frames, idx.unsqueeze(0).expand(m, -1), g.dtype)
    was_training = g.ens.training
    g.ens.eval()
    decoded = g.ens.decode_position(g.ens.encode(batch.obs))  # (M, N, K, 3)
    g.ens.train(was_training)
    for w, d, t in zip(g.writers, decoded, batch.positions, strict=True):
        w.add_image("eval/decoded_vs_true_positions", positions_image(d, t), g.step)


def end_epoch(g: GroupRun, heads: bool) -> None:
    """After an epoch: held-out numbers into TensorBoard and the history, a checkpoint."""
    rows = evaluate_transitions(g.ens, g.frames, g.eval_t, g.cfg, heads=heads)
    if heads:
        g.log("eval", [{k: r[k] for k in ("position_rmse_cm", "in_hand_accuracy")}
                       for r in rows])
        log_positions_image(g)
        g.history.append({"heads_epoch": g.heads_epoch, "step": g.step, "eval": rows})
    else:
        g.log("eval", rows)
        g.history.append({"epoch": g.epoch, "step": g.step, "eval": rows})
    g.save()


def train_group(cfg: TrainConfig, group: int, members: list[int],
                device: str | None = None) -> dict[str, Any]:
    """Train (or resume) one group of members as one vectorised ensemble; see the module doc.

    ``device`` overrides ``cfg.device`` (a Ray worker passes its own). Returns the group's
    summary: members, seeds, epochs, steps, wall time, member-samples per second and the last
    held-out numbers of every member.
    """
    g = setup_group(cfg, group, members, device)
    report_progress(len(members) * (g.epoch + g.heads_epoch))  # done before this job
    start = time.perf_counter()
    try:
        while g.epoch < cfg.epochs:
            contrastive_epoch(g)
            g.epoch += 1
            end_epoch(g, heads=False)
            _maybe_inject_fault(Path(cfg.out), group, g.epoch)
        while g.heads_epoch < cfg.heads_epochs:
            heads_epoch(g)
            g.heads_epoch += 1
            end_epoch(g, heads=True)
    finally:
        for w in g.writers:
            w.close()
    wall = time.perf_counter() - start
    return {"group": group, "members": members, "seeds": g.seeds, "epoch": g.epoch,
            "heads_epoch": g.heads_epoch, "step": g.step, "wall_s": wall,
            "member_samples_per_s": g.samples / wall if g.samples else None,
            "held_out": "validation" if len(g.val_t) else "training",
            "last_eval": g.history[-1]["eval"] if g.history else None}


# ------------------------------------------------------------------------------ the driver


def _group_job(payload: dict[str, Any], spec: WorkerSpec) -> dict[str, Any]:
    """One job of :func:`cluster.driver.run_jobs`: train the payload's group on the worker's
    device."""
    cfg = TrainConfig(**payload["config"])
    return train_group(cfg, payload["group"], payload["members"], device=spec.device)


def resume_config(run: str | Path, **given: Any) -> TrainConfig:
    """The config to resume ``run`` with: its stored config, updated by the non-None ``given``
    values, which may differ only in :data:`RESUME_FREE`. Raises ConfigError otherwise."""
    path = Path(run) / "config.json"
    require(path.is_file(), f"nothing to resume: {str(path)!r} does not exist")
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    stored = {k: v for k, v in json.loads(path.read_text())["train"].items() if k in names}
    given = {k: v for k, v in given.items() if v is not None}
    if "model" in given:
        given["model"] = {**stored.get("model", {}), **given["model"]}
    diff = resume_mismatch(stored, given, free=RESUME_FREE)
    require(not diff, f"cannot resume {str(run)!r} with other settings: "
            f"{describe_mismatch(diff)}")
    return TrainConfig(**{**stored, "overwrite": False, **given, "resume": True,
                          "out": str(run)})


def _clear_outputs(run: Path) -> None:
    """Remove what an earlier run wrote into ``run`` (for ``overwrite``)."""
    for name in ("checkpoints", "tensorboard"):
        if (run / name).exists():
            shutil.rmtree(run / name)
    for name in ("config.json", "summary.json", "metrics.json"):
        (run / name).unlink(missing_ok=True)


def _open_training_data(cfg: TrainConfig) -> tuple[Dataset, ModelConfig]:
    """The verified dataset and the model of ``cfg``; refuses a dataset of too few
    transitions for one batch."""
    ds = open_dataset(cfg.data, verify=True)
    if ds.kind != "transitions":
        raise DatasetError(f"{cfg.data}: training needs a transitions dataset, got {ds.kind}")
    model_cfg = resolve_model_config(cfg, ds.nobj)
    n_train = len(split_transitions(dataset_episode_of_transition(ds), cfg.val_fraction,
                                    cfg.seed)[0])
    require(n_train >= cfg.batch_size, f"{n_train} training transitions are fewer than one "
            f"batch of {cfg.batch_size}; lower the batch size or collect more data")
    return ds, model_cfg


def _run_groups(cfg: TrainConfig, run: Path, ds: Dataset, model_cfg: ModelConfig,
                ) -> list[list[int]]:
    """The member groups of the run in ``run``: a resumed run's (its checkpoints checked here,
    not inside a worker), else new ones (``run`` cleared for ``overwrite``)."""
    stored = resumed_run_config(cfg)
    if stored:
        groups = stored["groups"]
        identity = run_identity(cfg, model_cfg, ds.manifest)
        for g, members in enumerate(groups):
            if group_checkpoint_path(run, g).exists():
                seeds = [member_seed(cfg.seed, m) for m in members]
                load_checkpoint(group_checkpoint_path(run, g),
                                {**identity, "members": members, "seeds": seeds})
        return groups
    if cfg.overwrite:
        _clear_outputs(run)
    return split_groups(cfg.ensemble, cfg.workers)


def _write_run_config(cfg: TrainConfig, run: Path, ds: Dataset, model_cfg: ModelConfig,
                      groups: list[list[int]]) -> None:
    """``RUN/config.json``: the resolved config, model, seeds, groups and dataset identity."""
    run.mkdir(parents=True, exist_ok=True)
    resolved = {
        "train": asdict(cfg), "model_config": asdict(model_cfg),
        "latent_dim": model_cfg.latent_dim, "label": ABLATION_LABELS[cfg.ablation],
        "member_seeds": [member_seed(cfg.seed, m) for m in range(cfg.ensemble)],
        "groups": groups,
        "dataset": {"path": str(Path(cfg.data).resolve()), "env": ds.env, "split": ds.split,
                    "tasks": ds.tasks, "nobj": ds.nobj, "counts": ds.manifest["counts"],
                    "shards": [s["sha256"] for s in ds.manifest["shards"]]},
    }
    atomic_write_text(run / "config.json", json.dumps(canonical(resolved), indent=2))


def _train_groups(cfg: TrainConfig, groups: list[list[int]]) -> tuple[list[dict], bool]:
    """Every group as one job of :func:`cluster.driver.run_jobs` (inline for one worker);
    returns the groups' summaries and whether Ctrl-C stopped the run."""
    payloads = [{"config": asdict(cfg), "group": g, "members": grp}
                for g, grp in enumerate(groups)]
    per_member = cfg.epochs + cfg.heads_epochs
    plan: WorkerPlan | None = None
    try:
        plan = plan_workers(cfg.workers, device=cfg.device, jobs=len(payloads),
                            address=cfg.address)
        return run_jobs(_group_job, payloads, plan, max_retries=cfg.max_retries,
                        progress=lambda r: len(r["members"]) * per_member,
                        total=cfg.ensemble * per_member, progress_unit="member-epoch",
                        desc="train", show_progress=cfg.progress), False
    except KeyboardInterrupt:
        return [], True
    finally:
        if plan is not None and plan.embedded:
            shutdown_ray()


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) ``cfg``: write ``config.json``, train every group, write ``summary.json``.

    Returns the summary (``interrupted`` is True after Ctrl-C; the checkpoints of the completed
    epochs stay, ``resume`` continues). Raises ConfigError (CheckpointError is one) or
    DatasetError for unusable input, before any work.
    """
    validate(cfg)
    run = Path(cfg.out)
    require(cfg.resume or cfg.overwrite or not run.exists()
            or (run.is_dir() and not any(run.iterdir())),
            f"output {str(run)!r} exists and is not empty; pass --overwrite or choose "
            "another --out")
    ds, model_cfg = _open_training_data(cfg)
    groups = _run_groups(cfg, run, ds, model_cfg)
    _write_run_config(cfg, run, ds, model_cfg, groups)
    start = time.perf_counter()
    results, interrupted = _train_groups(cfg, groups)
    summary = {
        "out": str(run), "label": ABLATION_LABELS[cfg.ablation], "ensemble": cfg.ensemble,
        "latent_dim": model_cfg.latent_dim, "groups": groups,
        "wall_s": time.perf_counter() - start, "interrupted": interrupted,
        "member_samples_per_s": sum(r["member_samples_per_s"] or 0.0 for r in results) or None,
        "per_group": results,
    }
    atomic_write_text(run / "summary.json", json.dumps(summary, indent=2))
    return summary
