"""The online TIMR tracker (thesis Algorithm 1) and its ST (ADNet-style) variant.

``initialize(frame, box)`` trains fresh heads on the first frame; ``track(frame)`` runs the
refinement loop, scores the result, re-detects on failure, stores samples and updates the
model. Both return a :class:`~tracker_core.trace.FrameTrace`: the tracker never draws,
logs to a viewer, or writes files.

Choices where Algorithm 1 is silent (all in :class:`~tracker_core.params.TrackerParams`):

* Features of every box of a frame are bilinear samples of the dense maps of one search
  region (tracker_core.patches, tracker_core.backbones), computed once per frame and again
  only if a box leaves it.
* Proposals (``TrackerParams.proposals``, ours): before refining, the Confidence-Net scores
  gaussian candidates around the last box on those maps, and the refinement starts from the
  mean of the best ones (MDNet's estimate); the trace keeps them (``FrameTrace.proposals``).
  They are ranked by probability: where many saturate at 1.0 the order among them is
  arbitrary (MDNet ranks by the raw logit; not changed here, see docs/results.md).
* The Confidence-Net score of every visited box comes from the same forward pass as its
  refinement probabilities, so "every visited box with q > 0.5" needs no extra work.
* The loop also stops when a step returns to a box visited on this frame (within a quarter
  step): left-right-left cycles would otherwise run to ``max_iter`` (ADNet does the same).
* When re-detection fails too, the frame keeps the previous estimate (py-MDNet), so a
  lost target does not drag the box away.
* Box regression (``TrackerParams.bbox_regression_samples``, ours: MDNet's): an accepted
  frame reports its refined box regressed by a ridge fit of the first frame
  (tracker_core.regression); the next frame searches from the refined box
  (``FrameTrace.tracked_box``), so the tracking is the same as without it.
* Online updates optimise the Transformation-Net and Confidence-Net losses summed (the
  offline alternation is kept for offline training), in one forward pass. Hard negatives
  are picked from each iteration's own pool, but the pools of an update are scored
  together with the update's starting weights (``hard_negative_rescore``; the first frame,
  whose heads start random, rescores every iteration): one eval pass instead of ten.
* With ``update_lag > 0`` (ours, for speed) updates train a copy of conv4-fc9 on a second
  thread while tracking goes on; the trained weights replace the tracking ones at a fixed
  frame (never a timing-dependent one), so a seed still gives the same boxes. The update's
  trace is on the frame where its weights took over (``UpdateTrace.lag_frames``).
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from tracker_core import actions as act
from tracker_core import regression, sampling
from tracker_core.backbones import FeatureMaps
from tracker_core.boxes import Box, clip_cxcywh, iou_cxcywh
from tracker_core.memory import FrameSamples, Memories, SampleSet, collect, sample_counts
from tracker_core.network import TIMRNet
from tracker_core.params import TrackerParams, resolve_precision
from tracker_core.patches import SearchRegion, as_rgb, padded_size, region_around
from tracker_core.trace import (
    FrameTrace,
    IterationTrace,
    RecheckTrace,
    RedetectionTrace,
    Timings,
    UpdateReason,
    UpdateTrace,
)

_Draw = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # transformation, positive, pool rows


class _PendingUpdate:
    """An online update training on its own thread until ``wait`` joins it."""

    def __init__(self, train: Callable[[], UpdateTrace], started: int, apply_at: int) -> None:
        self.started = started  # the frame whose memory it trains on
        self.apply_at = apply_at  # the frame whose tracking uses the trained weights
        self._result: UpdateTrace | None = None
        self._error: BaseException | None = None
        # not a daemon: an interpreter exiting with an update in flight waits for it (< 1 s)
        # instead of killing a thread inside torch (which aborts the process)
        self._thread = threading.Thread(target=self._run, args=(train,), name="timr-update")
        self._thread.start()

    def _run(self, train: Callable[[], UpdateTrace]) -> None:
        try:
            self._result = train()
        except BaseException as exc:  # re-raised on the tracking thread by wait()
            self._error = exc

    def wait(self, index: int) -> UpdateTrace:
        """Join; -> the update's trace for frame ``index`` (where its weights take over)."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        assert self._result is not None
        return dataclasses.replace(self._result, lag_frames=index - self.started)


def _training_copy(net: TIMRNet) -> TIMRNet:
    """A copy of ``net`` that shares its frozen trunk, for training on another thread."""
    memo: dict[int, object] = {id(net.backbone): net.backbone}
    memo[id(net.dropout_generator)] = net.dropout_generator
    return copy.deepcopy(net, memo)


@dataclass
class _FrameFeatures:
    """Dense conv3 maps of the current frame, computed on demand."""

    frame: np.ndarray
    reference: np.ndarray  # sets the scale of every region of this frame
    regions: list[tuple[SearchRegion, FeatureMaps]]
    seconds: float = 0.0


class TIMRTracker:
    """One target, one sequence. Not thread-safe; make one per run."""

    def __init__(self, net: TIMRNet, params: TrackerParams | None = None, seed: int = 0) -> None:
        self.params = params or TrackerParams(mode=net.config.mode)
        if self.params.mode != net.config.mode:
            raise ValueError(
                f"params mode {self.params.mode!r} != network mode {net.config.mode!r}"
            )
        self.params = resolve_precision(self.params)  # "auto": what this CPU runs
        self.net = net
        # what online updates train: ``net`` itself, or (update_lag > 0) a copy trained on the
        # update thread whose weights are copied into ``net`` when they take over
        self._trainer = net if self.params.update_lag == 0 else _training_copy(net)
        self._pending: _PendingUpdate | None = None
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        # torch randomness of this run (fresh heads, dropout masks) from its own generator.
        self._torch_rng = torch.Generator().manual_seed(seed)
        self._trainer.dropout_generator = self._torch_rng
        self._box: np.ndarray | None = None
        self._frame_size = (0, 0)
        self._frame_index = -1
        self._trans = self.params.candidate_trans
        self._failure_streak = 0  # consecutive failed frames
        # failure_update_fresh: the newest short-memory frame the last failure update saw
        self._failure_trained_on: int | None = None
        # motion_prior: the target centre's velocity (px per frame) and the last accepted
        # centre it is measured from (None after a failed frame)
        self._velocity = np.zeros(2)
        self._last_centre: np.ndarray | None = None
        # (w, h) of the boxes accepted since the first frame: the target's typical size
        self._sizes: deque[np.ndarray] = deque(maxlen=self.params.long_memory_frames)
        self._typical: np.ndarray | None = None  # their median, while no size is added
        self._regressor: regression.BoxRegressor | None = None  # bbox_regression_samples
        # the regression's samples come from their own stream: without feedback, a run with
        # the regression tracks exactly as one without (only the reported boxes differ)
        self._regression_rng = np.random.default_rng((seed, 1))
        # the given boxes' samples (the first frame's, learn_keyframes'): anchor_share
        self._anchors: list[FrameSamples] = []
        # recheck_interval: the model as the given boxes left it (never trained again), the
        # wide searches' own random stream (a run tracks as one without until a box moves),
        # and how many accepted frames in a row it has doubted
        self._reference: TIMRNet | None = None
        self._recheck_rng = np.random.default_rng((seed, 2))
        self._doubt_streak = 0
        self._confirm_wait = 0  # recheck_confirm_wait: doubted frames left without a search
        # recheck_sightings: where the last rechecks found the target elsewhere, how often
        self._sighting: np.ndarray | None = None
        self._sightings = 0
        self._memories = Memories(
            self.params.short_memory_frames,
            self.params.long_memory_frames,
            self.params.long_memory_keep,
            self._rng,
        )
        p = self.params
        trainer = self._trainer
        online = trainer.online_parameters()
        head_ids = {
            id(q)
            for h in [*trainer.transform_heads, *trainer.confidence_heads]
            for q in h.parameters()
        }
        body = [q for q in online if id(q) not in head_ids]
        heads = [q for q in online if id(q) in head_ids]
        for q in net.backbone.parameters():
            q.requires_grad_(False)

        def sgd(lr: float) -> torch.optim.SGD:
            return torch.optim.SGD(
                [{"params": body, "lr": lr}, {"params": heads, "lr": lr * p.head_lr_multiplier}],
                lr=lr,
                momentum=p.momentum,
                weight_decay=p.weight_decay,
                foreach=True,  # one fused pass over the parameters: ~2x faster steps here
            )

        self._init_opt = sgd(p.lr_init)
        self._update_opt = sgd(p.lr_update)

    # ------------------------------------------------------------------ features
    def _features(self, ff: _FrameFeatures, boxes: np.ndarray) -> torch.Tensor:
        """(N, C, 3, 3) cell features of cxcywh ``boxes`` on the current frame."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        stride = self.params.cell_stride
        for region, fmaps in reversed(ff.regions):
            grid = region.cell_grid(boxes, stride)
            if region.inside(grid, tolerance=0.5).all():
                return fmaps.sample(grid)
        region, fmaps = self._new_region(ff, boxes, self.params.max_region_px)
        return fmaps.sample(region.cell_grid(boxes, stride))

    def _new_region(
        self, ff: _FrameFeatures, boxes: np.ndarray, max_px: int, margin: int | None = None
    ) -> tuple[SearchRegion, FeatureMaps]:
        """The trunk's maps of a new region of the frame covering ``boxes`` (up to ``max_px``
        input pixels a side; ``margin`` cells around them, default ``search_margin_cells``),
        kept in ``ff``."""
        p = self.params
        backbone = self.net.backbone
        region = region_around(
            ff.reference,
            boxes,
            p.search_margin_cells if margin is None else margin,
            max_px,
            p.cell_stride,
            backbone.geometry,
            p.region_scale,
        )
        t0 = time.perf_counter()
        fmaps = backbone.dense_maps(region.render(ff.frame), p.trunk_bfloat16 == "tail")
        ff.seconds += time.perf_counter() - t0
        ff.regions.append((region, fmaps))
        return region, fmaps

    def _covered(self, ff: _FrameFeatures, boxes: np.ndarray) -> np.ndarray:
        """Which boxes the frame's first region covers (samples are drawn inside it)."""
        if not ff.regions:
            return np.ones(len(boxes), bool)
        return ff.regions[0][0].covers(boxes, cell_stride=self.params.cell_stride)

    @staticmethod
    def _set_training(net: TIMRNet, training: bool) -> None:
        """``net.train(training)`` only on a change (it walks conv4-fc9's modules)."""
        if net.training != training:
            net.train(training)

    @torch.no_grad()
    def _score(
        self, feats: torch.Tensor, net: TIMRNet | None = None, bf16: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Eval-mode heads: (transformation probabilities, confidence = P(target)); ``bf16``:
        the products in bfloat16 (hard-negative mining only)."""
        net = net or self.net
        self._set_training(net, False)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            trans, conf = net(feats, onednn=self.params.onednn_scoring)
        return trans.float().softmax(dim=-1), conf.float().softmax(dim=-1)[:, 1]

    def _publish(self) -> None:
        """The trainer's conv4-fc9 weights take over tracking (no-op when they are one)."""
        if self._trainer is self.net:
            return
        with torch.no_grad():
            live, trained = self.net.online_parameters(), self._trainer.online_parameters()
            for dst, src in zip(live, trained, strict=True):
                dst.copy_(src)

    def _apply_pending(self, index: int) -> tuple[UpdateTrace, float]:
        """Join the update in flight and track with its weights from frame ``index`` on
        (or, at the end of a frame, from the next); -> (its trace, seconds waited)."""
        assert self._pending is not None
        t0 = time.perf_counter()
        pending, self._pending = self._pending, None
        trace = pending.wait(index)
        self._publish()
        return trace, time.perf_counter() - t0

    # ------------------------------------------------------------------ API
    def initialize(
        self, frame: np.ndarray, box: Box, index: int = 0, rejected: Sequence[Box] = ()
    ) -> FrameTrace:
        """Train fresh fc6-fc9 (and conv4-fc5) on the first frame (Algorithm 1, lines 1-3).

        ``rejected`` (ours, issue 14): boxes on this frame that are known not to be the
        target (an annotator's correction replaced them); with ``rejected_negatives``
        each gives that many negatives around it, first among the first frame's negatives
        (so the memories keep them)."""
        t_start = time.perf_counter()
        p = self.params
        img = as_rgb(frame)
        h, w = img.shape[:2]
        self._frame_size = (w, h)
        if self._pending is not None:  # re-initialised while an update was in flight
            self._apply_pending(index)
        self._trainer.reset_heads(self._torch_rng)
        target = clip_cxcywh(box.to_array(), w, h)[0]
        ff = _FrameFeatures(img, target, [])
        t0 = time.perf_counter()
        data = self._given_box_samples(
            ff, target, p.init_transform_pool, p.init_positives, p.init_negatives, rejected
        )
        t_mem = time.perf_counter() - t0 - ff.seconds
        counts = (len(data.transform_features), len(data.positives), len(data.negatives))
        update = self._train(
            data,
            self._plan(counts, p.init_iterations, p.init_transform_batch),
            self._init_opt,
            "first_frame",
            "initial",
            p.init_hard_negative_rescore,
        )
        self._publish()
        self._keep_reference()
        keep = FrameSamples(
            index=index,
            transform_features=data.transform_features[: p.transform_batch].half(),
            transform_labels=data.transform_labels[: p.transform_batch],
            positives=data.positives[: p.init_memory_positives].half(),
            negatives=data.negatives[: p.init_memory_negatives].half(),
        )
        self._memories.push(keep)
        self._anchors = [keep]
        t0, feat_before = time.perf_counter(), ff.seconds
        self._regressor = self._fit_regressor(ff, target)
        t_regress = time.perf_counter() - t0 - (ff.seconds - feat_before)
        self._box = target
        self._failure_streak = 0
        self._failure_trained_on = None
        self._velocity = np.zeros(2)
        self._last_centre = target[:2].copy()
        self._sizes.clear()  # a given box sets the size (the app's corrections re-initialise)
        self._add_size(target)
        self._frame_index = index
        _, conf = self._score(self._features(ff, target))
        total = time.perf_counter() - t_start
        return FrameTrace(
            index=index,
            start_box=target.copy(),
            iterations=(),
            box=target.copy(),
            confidence=float(conf[0]),
            failed=False,
            update=update,
            timings=Timings(
                features=ff.seconds,
                memory=t_mem,
                update=update.seconds,
                regress=t_regress,
                total=total,
            ),
        )

    def learn_keyframes(
        self,
        keyframes: Sequence[tuple[np.ndarray, Box] | tuple[np.ndarray, Box, Sequence[Box]]],
        iterations: int | None = None,
    ) -> UpdateTrace | None:
        """Also learn from boxes given on other frames of the sequence (ours, issue 14: an
        annotator's keyframes); call after :meth:`initialize`, before tracking.

        Each ``(frame, box)`` gives first-frame-style samples, as many as the first frame
        puts in the memories (``transform_batch`` transformation samples,
        ``init_memory_positives`` positives, ``init_memory_negatives`` negatives at
        ``init_negative_iou``), pushed into the long memory only (stamped with the current
        frame, so they age like the first frame's, and at full size: the boxes are given,
        not estimated); a third element, boxes on that frame known not to be the target,
        adds ``rejected_negatives`` negatives around each (as :meth:`initialize`'s
        ``rejected``). Then conv4-fc9 train ``iterations`` (default ``update_iterations``)
        on the long memory with the first frame's optimiser. -> that update's trace (reason
        ``first_frame``, memory ``long``), or None without keyframes (nothing changes, the
        random stream included)."""
        if self._box is None:
            raise RuntimeError("call initialize() before learn_keyframes()")
        if not keyframes:
            return None
        t0 = time.perf_counter()
        p = self.params
        if self._pending is not None:
            self._apply_pending(self._frame_index)
        w, h = self._frame_size
        for frame, box, *rest in keyframes:
            rejected: Sequence[Box] = rest[0] if rest else ()
            img = as_rgb(frame)
            if img.shape[1] != w or img.shape[0] != h:
                raise ValueError(
                    f"keyframe size {img.shape[1]}x{img.shape[0]} differs from the first "
                    f"frame's {w}x{h}"
                )
            target = clip_cxcywh(box.to_array(), w, h)[0]
            data = self._given_box_samples(
                _FrameFeatures(img, target, []),
                target,
                p.transform_batch,
                p.init_memory_positives,
                p.init_memory_negatives,
                rejected,
            )
            given = FrameSamples(
                index=self._frame_index,
                transform_features=data.transform_features.half(),
                transform_labels=data.transform_labels,
                positives=data.positives.half(),
                negatives=data.negatives[: p.init_memory_negatives].half(),
            )
            self._memories.long.push(given)
            self._anchors.append(given)
        frames = self._memories.long.frames()
        n = p.update_iterations if iterations is None else iterations
        draws = self._plan(sample_counts(frames), n, p.transform_batch)
        trace = self._train(
            collect(frames), draws, self._init_opt, "first_frame", "long", p.hard_negative_rescore
        )
        self._publish()
        self._keep_reference()
        return dataclasses.replace(trace, seconds=time.perf_counter() - t0)

    def _keep_reference(self) -> None:
        """The reference model of ``recheck_interval`` and ``wide_redetect_every``: a copy of
        the weights the given boxes just trained (it shares the frozen trunk)."""
        self._forget_doubt()
        self._confirm_wait = 0
        if self.params.recheck_interval or self.params.wide_redetect_every:
            self._reference = _training_copy(self.net)

    def _given_box_samples(
        self,
        ff: _FrameFeatures,
        target: np.ndarray,
        n_transform: int,
        n_pos: int,
        n_neg: int,
        rejected: Sequence[Box] = (),
    ) -> SampleSet:
        """First-frame samples around a box the user gave: transformation samples, MDNet
        positives and negatives (IoU <= ``init_negative_iou``), all read from one region at
        the box's scale (negatives it does not cover are left out), the share of
        ``init_wide_negatives`` from a second, wider region, and in front of them the
        negatives around ``rejected`` boxes (:meth:`_rejected_negatives`)."""
        samples = self._near_and_wide_samples(ff, target, n_transform, n_pos, n_neg)
        if not rejected or not self.params.rejected_negatives:
            return samples
        extra = self._rejected_negatives(ff, target, rejected)
        if extra is None:
            return samples
        return dataclasses.replace(samples, negatives=torch.cat([extra, samples.negatives]))

    def _rejected_negatives(
        self, ff: _FrameFeatures, target: np.ndarray, rejected: Sequence[Box]
    ) -> torch.Tensor | None:
        """Features of negatives around boxes known not to be the target on this frame
        (ours, issue 14: what an annotator's correction replaced): each box itself and
        ``rejected_negatives - 1`` boxes overlapping it by IoU >= ``positive_iou``, all at
        IoU <= ``negative_iou`` with ``target`` (a rejected box that overlaps the target
        more is no negative and gives none), read from a region of their own; None when
        none is left."""
        p = self.params
        w, h = self._frame_size
        boxes = []
        for r in rejected:
            box = clip_cxcywh(r.to_array(), w, h)[0]
            if iou_cxcywh(box[None], target[None])[0] > p.negative_iou:
                continue  # near the target: no negative, and no draws
            near = sampling.positive_samples(
                self._rng, box, p.rejected_negatives - 1, p.positive_iou
            )
            boxes.append(np.vstack([box[None], near]))
        if not boxes:
            return None
        cand = np.vstack(boxes)
        cand = cand[iou_cxcywh(cand, target[None]) <= p.negative_iou]
        region, fmaps = self._new_region(ff, cand, p.init_wide_region_px)
        cand = cand[region.covers(cand, tolerance=0.5, cell_stride=p.cell_stride)]
        return fmaps.sample(region.cell_grid(cand, p.cell_stride)) if len(cand) else None

    def _near_and_wide_samples(
        self, ff: _FrameFeatures, target: np.ndarray, n_transform: int, n_pos: int, n_neg: int
    ) -> SampleSet:
        """:meth:`_given_box_samples` without the rejected boxes."""
        p = self.params
        rng = self._rng
        t_samples, t_labels = sampling.transform_batch(rng, target, n_transform, p.mode, p.sigma)
        pos = sampling.positive_samples(rng, target, n_pos, p.positive_iou)
        neg = sampling.negative_samples(rng, target, n_neg, p.init_negative_iou)
        self._features(ff, np.vstack([target[None], t_samples, pos, neg]))
        region = ff.regions[0][0]
        neg = neg[region.covers(neg, tolerance=0.5, cell_stride=p.cell_stride)]
        samples = SampleSet(
            transform_features=self._features(ff, t_samples),
            transform_labels=torch.from_numpy(t_labels),
            positives=self._features(ff, pos),
            negatives=self._features(ff, neg),
            frames=1,
        )
        n_wide = round(p.init_wide_negatives * n_neg / p.init_negatives)
        if not n_wide:
            return samples
        wide = sampling.negative_samples(
            rng, target, n_wide, p.init_negative_iou, trans=p.init_wide_negative_trans
        )
        region, fmaps = self._new_region(ff, wide, p.init_wide_region_px)
        wide = wide[region.covers(wide, tolerance=0.5, cell_stride=p.cell_stride)]
        wide_feats = fmaps.sample(region.cell_grid(wide, p.cell_stride))
        negatives = torch.cat([samples.negatives, wide_feats])
        order = torch.from_numpy(rng.permutation(len(negatives)))
        return dataclasses.replace(samples, negatives=negatives[order])

    def track(self, frame: np.ndarray, index: int | None = None) -> FrameTrace:
        """One frame of Algorithm 1 (lines 5-22)."""
        if self._box is None:
            raise RuntimeError("call initialize() before track()")
        t_start = time.perf_counter()
        p = self.params
        img = as_rgb(frame)
        h, w = img.shape[:2]
        if (w, h) != self._frame_size:
            raise ValueError(
                f"frame size {w}x{h} differs from the first frame's "
                f"{self._frame_size[0]}x{self._frame_size[1]}"
            )
        index = self._frame_index + 1 if index is None else index
        update: UpdateTrace | None = None
        t_update = 0.0
        if self._pending is not None and index >= self._pending.apply_at:
            update, t_update = self._apply_pending(index)
        start = self._box.copy()
        ff = _FrameFeatures(img, start, [])
        proposals = None
        t0 = time.perf_counter()
        refine_from = predicted = self._predicted(start)
        if p.proposals:
            proposals = self._propose(ff, refine_from, start)
            refine_from = proposals.candidates[proposals.chosen]
        t_propose = time.perf_counter() - t0 - ff.seconds
        feat_propose = ff.seconds
        # Lines 5-10: iterate refinements.
        t0 = time.perf_counter()
        iterations, box, conf, unconverged = self._refine(ff, refine_from)
        if proposals is not None:
            proposals.scores[proposals.chosen] = iterations[0].confidence
        t_refine = time.perf_counter() - t0 - (ff.seconds - feat_propose)
        # Ours: the reference model's word on an accepted box, and a wide search on its doubt.
        t0, feat_before = time.perf_counter(), ff.seconds
        reference, recheck = self._doubt(ff, box, conf)
        moved = recheck is not None and recheck.chosen >= 0
        if moved:
            assert recheck is not None
            box, conf = recheck.candidates[recheck.chosen], float(recheck.scores[recheck.chosen])
        t_recheck = time.perf_counter() - t0 - (ff.seconds - feat_before)
        # Lines 12-16: accept and remember (not a box the recheck just moved: it is a guess).
        t0, feat_before = time.perf_counter(), ff.seconds
        if conf > p.confidence_threshold:
            self._trans = p.candidate_trans
        remember = max(p.confidence_threshold, p.memory_threshold)
        if conf > remember and not moved:
            path = [] if unconverged else iterations  # a wandering path holds no positives
            visited = np.array([it.box_in for it in path if it.confidence > remember] + [box])
            self._memories.push(self._draw_frame_samples(ff, box, visited, index))
        t_mem = time.perf_counter() - t0 - (ff.seconds - feat_before)
        # Lines 17-19: re-detection.
        redetection = None
        t0 = time.perf_counter()
        feat_before = ff.seconds
        if conf <= p.confidence_threshold:
            redetection = self._redetect(ff, start)
            best = redetection.candidates[redetection.chosen]
            best_conf = float(redetection.scores[redetection.chosen])
            if best_conf > conf:
                box, conf = best, best_conf
            if conf <= p.confidence_threshold and conf < p.lost_follow:
                box = start  # still lost: keep the last estimate (py-MDNet)
            else:
                self._trans = p.candidate_trans
        t_redetect = time.perf_counter() - t0 - (ff.seconds - feat_before)
        # Ours: lost for a while, a search at the target's typical size far beyond the last box.
        every = p.wide_redetect_every
        if conf <= p.confidence_threshold and every and (self._failure_streak + 1) % every == 0:
            t0, feat_before = time.perf_counter(), ff.seconds
            recheck = self._search_frame(ff, start)
            if recheck.chosen >= 0:
                moved = True
                box = recheck.candidates[recheck.chosen]
                conf = float(recheck.scores[recheck.chosen])
                self._trans = p.candidate_trans
                self._forget_doubt()
            t_recheck += time.perf_counter() - t0 - (ff.seconds - feat_before)
        failed = conf <= p.confidence_threshold
        result = box
        t0, feat_before = time.perf_counter(), ff.seconds
        self._follow(box, failed, redetection is not None or moved)
        if not failed:
            self._failure_streak = 0
            self._add_size(box)
            if self._regressor is not None:
                result = self._regress(ff, box)
                if p.bbox_regression_feedback:
                    box = result
        t_regress = time.perf_counter() - t0 - (ff.seconds - feat_before)
        # Lines 20-22: updates.
        reason: UpdateReason | None = None
        if failed:
            self._failure_streak += 1
            # the first failure frame of a streak, then one in ``failure_update_gap``
            if (self._failure_streak - 1) % p.failure_update_gap == 0 and self._fresh_failure():
                reason = "failure"
        elif index % p.update_interval == 0:
            reason = "periodic"
        if reason is not None:
            t0 = time.perf_counter()
            if self._pending is not None:  # updates train one at a time, in order
                assert update is None  # (one in flight was not due at this frame's start)
                update, _ = self._apply_pending(index)
            done = self._update(reason, index)
            update = done or update
            t_update += time.perf_counter() - t0
        self._box = box
        self._frame_index = index
        return FrameTrace(
            index=index,
            start_box=start,
            iterations=tuple(iterations),
            box=result.copy(),
            confidence=float(conf),
            failed=failed,
            tracked_box=None if result is box else box.copy(),
            redetection=redetection,
            update=update,
            proposals=proposals,
            unconverged=unconverged,
            predicted_box=None if predicted is start else predicted.copy(),
            reference_confidence=reference,
            recheck=recheck,
            timings=Timings(
                features=ff.seconds,
                propose=t_propose,
                refine=t_refine,
                redetect=t_redetect,
                recheck=t_recheck,
                memory=t_mem,
                update=t_update,
                regress=t_regress,
                total=time.perf_counter() - t_start,
            ),
        )

    @property
    def box(self) -> Box:
        """Where the next frame's search starts: the last refined box, not its regression
        (a frame's reported result is its ``FrameTrace.box``)."""
        if self._box is None:
            raise RuntimeError("tracker is not initialised")
        return Box.from_array(self._box)

    # ------------------------------------------------------------------ steps
    def _refine(
        self, ff: _FrameFeatures, start: np.ndarray
    ) -> tuple[list[IterationTrace], np.ndarray, float, bool]:
        """Lines 5-11 from ``start``: -> (iterations, box, its confidence, whether the loop
        ran ``max_iter`` steps without a stop and the frame fell back to ``start``)."""
        p = self.params
        w, h = self._frame_size
        box = start
        iterations: list[IterationTrace] = []
        conf = 0.0
        stopped = False
        visited = [box]
        for _ in range(p.max_iter):
            probs, q = self._score(self._features(ff, box))
            chosen = probs[0].argmax(dim=-1).numpy()
            conf = float(q[0])
            new_box = clip_cxcywh(act.apply(p.mode, box, chosen, p.sigma), w, h)[0]
            iterations.append(
                IterationTrace(
                    box_in=box,
                    probabilities=probs[0].numpy().copy(),
                    actions=tuple(int(a) for a in chosen),
                    box_out=new_box,
                    confidence=conf,
                )
            )
            if act.is_stop(p.mode, chosen) or _revisits(new_box, visited, p.sigma):
                stopped = True  # a cycle (e.g. left, right, left) would never end
                break
            box = new_box
            visited.append(box)
        if not stopped and p.unconverged_fallback:
            return iterations, start, iterations[0].confidence, True
        if not stopped:  # max_iter reached: score the box we ended on (line 11)
            _, q = self._score(self._features(ff, box))
            conf = float(q[0])
        return iterations, box, conf, False

    def _fit_regressor(
        self, ff: _FrameFeatures, target: np.ndarray
    ) -> regression.BoxRegressor | None:
        """The box regression of a given box's frame (``bbox_regression_samples``)."""
        p = self.params
        if not p.bbox_regression_samples:
            return None
        boxes = sampling.regression_samples(self._regression_rng, target, p.bbox_regression_samples)
        w, h = self._frame_size
        boxes = clip_cxcywh(boxes, w, h)
        return regression.fit(
            self._features(ff, boxes),
            regression.offsets(boxes, target),
            p.bbox_regression_alpha,
            p.bbox_regression_max_offset,
        )

    def _regress(self, ff: _FrameFeatures, box: np.ndarray) -> np.ndarray:
        """The regressed ``box`` (a new array), clipped to the frame."""
        assert self._regressor is not None
        w, h = self._frame_size
        out = self._regressor.predict(self._features(ff, box), box[None])
        return clip_cxcywh(out, w, h)[0]

    def _draw_frame_samples(
        self, ff: _FrameFeatures, box: np.ndarray, visited: np.ndarray, index: int
    ) -> FrameSamples:
        """Line 14: samples around the accepted box, labelled relative to it."""
        p = self.params
        rng = self._rng
        t_samples, t_labels = sampling.transform_batch(
            rng, box, p.frame_transform_samples, p.mode, p.sigma
        )
        keep = self._covered(ff, t_samples)
        neg = sampling.negative_samples(
            rng,
            box,
            p.frame_negatives * 20,
            p.negative_iou,
            p.update_negative_trans,
            p.update_negative_scale,
        )
        neg = neg[self._covered(ff, neg)]
        hard = min(p.frame_hard_negatives, p.frame_negatives)
        if hard:
            neg = self._hardest_first(ff, neg[: p.frame_negative_pool], hard)
        neg = neg[: p.frame_negatives]
        if p.frame_positives:
            pos = sampling.positive_samples(rng, box, p.frame_positives, p.positive_iou)
            visited = np.vstack([visited, pos[self._covered(ff, pos)]])
        feats = self._features(ff, np.vstack([t_samples[keep], visited, neg]))
        n_t, n_p = int(keep.sum()), len(visited)
        return FrameSamples(
            index=index,
            transform_features=feats[:n_t].half(),
            transform_labels=torch.from_numpy(t_labels[keep]),
            positives=feats[n_t : n_t + n_p].half(),
            negatives=feats[n_t + n_p :].half(),
        )

    def _hardest_first(self, ff: _FrameFeatures, boxes: np.ndarray, k: int) -> np.ndarray:
        """``boxes`` with the ``k`` the Confidence-Net scores highest moved to the front."""
        if len(boxes) <= k:
            return boxes
        _, scores = self._score(self._features(ff, boxes))
        top = scores.topk(k).indices.numpy()
        rest = np.setdiff1d(np.arange(len(boxes)), top)
        return boxes[np.concatenate([top, rest])]

    def _add_size(self, box: np.ndarray) -> None:
        self._sizes.append(box[2:].copy())
        self._typical = None

    def _typical_size(self) -> np.ndarray:
        """(w, h): the median of the accepted boxes' sizes, computed once until a size is
        added (so once per failure streak)."""
        if self._typical is None:
            self._typical = np.median(np.array(self._sizes), axis=0)
        return self._typical

    def _predicted(self, last: np.ndarray) -> np.ndarray:
        """Where this frame's search starts: the last box moved by ``motion_prior`` of the
        velocity (the last box itself when the prior is off or the velocity unknown)."""
        if not self.params.motion_prior or not self._velocity.any():
            return last
        moved = last.copy()
        moved[:2] += self.params.motion_prior * self._velocity
        w, h = self._frame_size
        return clip_cxcywh(moved, w, h)[0]

    def _follow(self, box: np.ndarray, failed: bool, redetected: bool) -> None:
        """Update the velocity with an accepted frame's step. A frame whose refinement
        failed forgets it: a re-detected box's jump is no motion, a held box none."""
        p = self.params
        if failed or redetected:
            self._velocity[:] = 0.0
            self._last_centre = None if failed else box[:2].copy()
            return
        if self._last_centre is not None:
            step = box[:2] - self._last_centre
            limit = p.motion_max_step * box[2:].mean()
            norm = float(np.hypot(*step))
            if norm > limit:
                step *= limit / norm
            self._velocity += p.motion_smoothing * (step - self._velocity)
        self._last_centre = box[:2].copy()

    def _propose(
        self, ff: _FrameFeatures, around: np.ndarray, last: np.ndarray
    ) -> RedetectionTrace:
        """Score gaussian candidates around ``around`` (it first, then ``last`` where it
        differs) and start from the top ones' mean."""
        p = self.params
        w, h = self._frame_size
        cand = sampling.gaussian_samples(
            self._rng, around, p.proposals - 1, p.proposal_trans, p.proposal_scale
        )
        first = [around] if np.array_equal(around, last) else [around, last]
        cand = clip_cxcywh(np.vstack([*first, cand]), w, h)
        _, scores = self._score(self._features(ff, cand))
        top = scores.topk(p.proposal_top).indices.numpy()
        mean = clip_cxcywh(cand[top].mean(axis=0, keepdims=True), w, h)
        # the mean's score is the refinement's first (same box, same map): track() fills it in
        return RedetectionTrace(
            candidates=np.vstack([cand, mean]),
            scores=np.append(scores.numpy(), np.nan).astype(np.float32),
            chosen=len(cand),
            search_scale=p.proposal_trans,
        )

    def _doubt(
        self, ff: _FrameFeatures, box: np.ndarray, conf: float
    ) -> tuple[float | None, RecheckTrace | None]:
        """``recheck_interval``: the reference model's score of an accepted refined box, and
        the wide search its doubt starts (on the first doubted frame of a streak, then on
        every ``recheck_interval``-th); -> (score or None, search or None)."""
        p = self.params
        if not p.recheck_interval or self._reference is None or conf <= p.confidence_threshold:
            return None, None
        reference = float(self._reference_score(ff, box)[0])
        if reference >= p.recheck_below:
            self._forget_doubt()
            return reference, None
        if self._confirm_wait:
            self._confirm_wait -= 1
            return reference, None
        self._doubt_streak += 1
        if (self._doubt_streak - 1) % p.recheck_interval:
            return reference, None
        recheck, best = self._recheck(ff, box)
        if recheck.confirmed:  # the reference found the target where the box is
            self._forget_doubt()
            self._confirm_wait = p.recheck_confirm_wait
            return reference, recheck
        if best < 0:
            self._sighting, self._sightings = None, 0
            return reference, recheck
        seen = recheck.candidates[best]
        again = self._sighting is not None and (
            float(iou_cxcywh(seen[None], self._sighting[None])[0]) >= p.recheck_overlap
        )
        self._sightings = self._sightings + 1 if again else 1
        self._sighting = seen
        moved = self._sightings >= p.recheck_sightings
        recheck = dataclasses.replace(
            recheck, chosen=best if moved else -1, sightings=self._sightings
        )
        if moved:
            self._forget_doubt()
        return reference, recheck

    def _forget_doubt(self) -> None:
        self._doubt_streak, self._sighting, self._sightings = 0, None, 0

    def _recheck(self, ff: _FrameFeatures, box: np.ndarray) -> tuple[RecheckTrace, int]:
        """Score boxes at the target's typical size around ``box`` with the reference (and
        those it accepts at ``recheck_accept`` with the online model too); find the one the
        reference scores highest among those both accept: where it overlaps ``box`` (IoU >=
        ``recheck_overlap``) it confirms the box; -> (the search, nothing chosen yet; the
        index of a find elsewhere, or -1)."""
        p = self.params
        w, h = self._frame_size
        typical = np.concatenate([box[:2], self._typical_size()])
        cand = sampling.uniform_samples(
            self._recheck_rng, typical, p.recheck_candidates, p.recheck_trans, p.candidate_scale
        )
        cand = clip_cxcywh(np.vstack([typical[None], cand]), w, h)
        # its own region at the typical size's scale (the samples this frame stores do not
        # depend on the search)
        wide, cand = self._own_region(ff, typical, cand)
        if not len(cand):  # (a lopsided span at the frame's edge): nothing to score
            none = np.zeros(0, np.float32)
            return RecheckTrace(cand, none, none, -1, p.recheck_trans), -1
        cand, live, ref, best = self._both_score(
            [(wide, cand)], [self._reference_score(wide, cand)]
        )
        overlap = float(iou_cxcywh(cand[best : best + 1], box[None])[0]) if best >= 0 else 0.0
        here = overlap >= p.recheck_overlap
        trace = RecheckTrace(
            candidates=cand,
            scores=live,
            reference_scores=ref,
            chosen=-1,
            search_scale=p.recheck_trans,
            confirmed=here,
        )
        return trace, best if not here else -1

    def _own_region(
        self,
        ff: _FrameFeatures,
        reference: np.ndarray,
        boxes: np.ndarray,
        margin: int | None = None,
    ) -> tuple[_FrameFeatures, np.ndarray]:
        """A region of ``ff``'s frame of its own, at ``reference``'s scale, covering ``boxes``
        (the frame's regions, and so the samples it stores, stay as they were); -> (its
        features, the boxes it covers: beyond its capped size a box would read the map's
        border). Its trunk time counts in ``ff``'s."""
        own = _FrameFeatures(ff.frame, reference, [])
        region, _ = self._new_region(own, boxes, self.params.max_region_px, margin)
        ff.seconds += own.seconds
        keep = region.covers(boxes, tolerance=0.5, cell_stride=self.params.cell_stride)
        return own, boxes[keep]

    def _both_score(
        self, groups: list[tuple[_FrameFeatures, np.ndarray]], refs: list[torch.Tensor]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Score candidates (``groups``: boxes, and the features whose regions cover them;
        ``refs``: the reference's scores of each group) with the online model where the
        reference accepts them at ``recheck_accept`` (nothing else can be chosen: half the
        scoring time; the others' online scores stay NaN); -> (candidates, online,
        reference, index of the reference's best among those both accept, or -1)."""
        p = self.params
        live_parts = []
        for (ff, group), ref in zip(groups, refs, strict=True):
            able = ref >= p.recheck_accept
            live = torch.full_like(ref, float("nan"))
            if bool(able.any()):
                live[able] = self._score(self._features(ff, group[able.numpy()]))[1]
            live_parts.append(live)
        cand = np.vstack([group for _, group in groups])
        live, ref = torch.cat(live_parts), torch.cat(refs)
        ranked = torch.where(live > p.confidence_threshold, ref, torch.full_like(ref, -1.0))
        best = int(ranked.argmax())
        found = float(ranked[best]) >= p.recheck_accept
        return (
            cand,
            live.numpy().astype(np.float32),
            ref.numpy().astype(np.float32),
            best if found else -1,
        )

    def _reference_score(self, ff: _FrameFeatures, boxes: np.ndarray) -> torch.Tensor:
        """The reference model's confidences of ``boxes`` on ``ff``'s regions."""
        assert self._reference is not None
        return self._score(self._features(ff, boxes), self._reference)[1]

    def _search_frame(self, ff: _FrameFeatures, around: np.ndarray) -> RecheckTrace:
        """``wide_redetect_every``: a grid of boxes at the target's typical size over the
        frame, within ``wide_redetect_span`` mean sides of ``around`` (the cost stays that
        of a fixed number of box sizes at any resolution), scored as a recheck's
        (``_both_score``) in regions of their own; the trace's ``chosen`` is the find (-1:
        none)."""
        p = self.params
        w, h = self._frame_size
        size = self._typical_size()
        side = float(size.mean())
        step = p.wide_redetect_step * side
        reach = p.wide_redetect_span * side

        def axis(centre: float, extent: float, box: float) -> np.ndarray:
            lo, hi = max(0.0, centre - reach), min(extent, centre + reach)
            span = max(0.0, hi - lo - box)
            n = int(span // step) + 1
            return lo + box / 2 + (span - step * (n - 1)) / 2 + step * np.arange(n)

        xs = axis(float(around[0]), w, float(size[0]))
        ys = axis(float(around[1]), h, float(size[1]))
        grid = np.array([[x, y, size[0], size[1]] for y in ys for x in xs])
        # tiles of candidates whose regions fit the cap: a region at this scale spans
        # ``max_region_px`` input pixels, less the boxes' crop windows; each tile's region
        # is set up at the typical size around the tile's own boxes
        probe = region_around(
            np.array([w / 2, h / 2, size[0], size[1]]),
            None,
            0,
            p.max_region_px,
            p.cell_stride,
            self.net.backbone.geometry,
            p.region_scale,
        )
        span = np.array([probe.frame_per_px_x, probe.frame_per_px_y]) * p.max_region_px
        tile = np.maximum(0.8 * span - padded_size(grid[0])[0], step)
        extent = grid[-1, :2] - grid[0, :2]
        tile = (extent + 1e-6) / np.maximum(1.0, np.ceil(extent / tile))  # even tiles
        keys = np.floor((grid[:, :2] - grid[0, :2]) / tile).astype(int)
        groups: list[tuple[_FrameFeatures, np.ndarray]] = []
        for key in np.unique(keys, axis=0):
            group = grid[(keys == key).all(axis=1)]
            centre = np.concatenate([group[:, :2].mean(0), size])
            tile_ff, group = self._own_region(ff, centre, group, margin=0)
            if len(group):
                groups.append((tile_ff, group))
        refs = [self._reference_score(f, g) for f, g in groups]
        if groups and p.wide_refine_top:
            finer = self._finer(ff, groups, refs)
            groups += finer
            refs += [self._reference_score(f, g) for f, g in finer]
        none = np.zeros(0, np.float32)
        cand, live, ref, best = (
            self._both_score(groups, refs) if groups else (np.zeros((0, 4)), none, none, -1)
        )
        return RecheckTrace(
            candidates=cand,
            scores=live,
            reference_scores=ref,
            chosen=best,
            search_scale=float("inf"),
        )

    def _finer(
        self,
        ff: _FrameFeatures,
        groups: list[tuple[_FrameFeatures, np.ndarray]],
        refs: list[torch.Tensor],
    ) -> list[tuple[_FrameFeatures, np.ndarray]]:
        """``wide_refine_top``: around each of the grid's boxes the reference scores highest
        (``refs``: its scores, group by group), ``wide_refine_samples`` boxes within a
        quarter of a side and 10 % of the size (and aspect), in a region of their own each."""
        p = self.params
        w, h = self._frame_size
        boxes = np.vstack([g for _, g in groups])
        ref = torch.cat(refs)
        out = []
        for k in ref.argsort(descending=True)[: p.wide_refine_top].tolist():
            centre = boxes[k]
            near = sampling.uniform_samples(
                self._recheck_rng, centre, p.wide_refine_samples, 0.25, 1.1, aspect=1.1
            )
            near = clip_cxcywh(near, w, h)
            own, near = self._own_region(ff, centre, near, margin=1)
            if len(near):
                out.append((own, near))
        return out

    def _redetect(self, ff: _FrameFeatures, around: np.ndarray) -> RedetectionTrace:
        """Line 17: score Gaussian candidates around the last estimate, widening if lost;
        ``candidate_size_anchor`` of them at the target's typical size."""
        p = self.params
        w, h = self._frame_size
        n_anchor = round(p.candidate_size_anchor * p.n_candidates)
        cand = sampling.gaussian_samples(
            self._rng, around, p.n_candidates - n_anchor, self._trans, p.candidate_scale
        )
        if n_anchor:
            typical = np.concatenate([around[:2], self._typical_size()])
            anchored = sampling.gaussian_samples(
                self._rng, typical, n_anchor, self._trans, p.candidate_scale
            )
            cand = np.vstack([cand, anchored])
        cand = clip_cxcywh(cand, w, h)
        _, scores = self._score(self._features(ff, cand))
        trace = RedetectionTrace(
            candidates=cand,
            scores=scores.numpy().astype(np.float32),
            chosen=int(scores.argmax()),
            search_scale=self._trans,
        )
        self._trans = min(self._trans * p.candidate_trans_growth, p.candidate_trans_limit)
        return trace

    def _fresh_failure(self) -> bool:
        """Whether a failure update may train now (``failure_update_fresh``: only on a short
        memory that gained a frame since the last one); marks the memory trained if so."""
        if not self.params.failure_update_fresh:
            return True
        frames = self._memories.short.frames()
        newest = frames[-1].index if frames else None
        if newest == self._failure_trained_on:
            return False
        self._failure_trained_on = newest
        return True

    def _update(self, reason: UpdateReason, index: int) -> UpdateTrace | None:
        """Train on a memory now (-> its trace), or start that on the update thread (-> None).

        The batches are drawn here, on the tracking thread, so the run's random stream does
        not depend on thread timing; the update thread only reads the memory's frames.
        """
        p = self.params
        short = reason == "failure"
        frames = (self._memories.short if short else self._memories.long).frames()
        anchors = (0, 0, 0)
        if p.anchor_share:  # the given boxes' rows first, then the memory's
            anchors = sample_counts(tuple(self._anchors))
            frames = (*self._anchors, *frames)
        draws = self._plan(sample_counts(frames), p.update_iterations, p.transform_batch, anchors)
        memory = "short" if short else "long"

        def train() -> UpdateTrace:
            t0 = time.perf_counter()
            data = collect(frames)
            trace = self._train(
                data, draws, self._update_opt, reason, memory, p.hard_negative_rescore
            )
            return dataclasses.replace(trace, seconds=time.perf_counter() - t0)

        if p.update_lag == 0:
            return train()
        self._pending = _PendingUpdate(train, index, index + (1 if short else p.update_lag))
        return None

    def _plan(
        self,
        counts: tuple[int, int, int],
        iterations: int,
        transform_batch: int,
        anchors: tuple[int, int, int] = (0, 0, 0),
    ) -> list[_Draw]:
        """Each iteration's rows: transformation samples, positives, negatives' pool
        (``anchors``: how many rows of each come first from the given boxes)."""
        return [self._draw_batch(counts, transform_batch, anchors) for _ in range(iterations)]

    def _train(
        self,
        data: SampleSet,
        draws: list[_Draw],
        opt: torch.optim.Optimizer,
        reason: UpdateReason,
        memory: str,
        rescore: int = 1,
    ) -> UpdateTrace:
        """SGD on conv4-fc9 from cached features; hard-negative mining for the confidences.

        Each iteration's batches are drawn as before (transformation samples, positives, a
        pool of negatives); the pools' negatives are scored in eval mode once every
        ``rescore`` iterations, for the pools of those iterations together, and each
        iteration keeps the most target-like of its own pool. One training forward
        carries both heads' samples; the losses are taken on their own rows.
        """
        t0 = time.perf_counter()
        p = self.params
        n_t, n_pos, n_neg = (len(data.transform_features), len(data.positives), len(data.negatives))
        t_losses: list[float] = []
        c_losses: list[float] = []
        params = [q for g in opt.param_groups for q in g["params"]]
        ready = n_t > 0 and n_pos > 0 and n_neg > 0
        net = self._trainer
        neg_scores = torch.empty(n_neg)
        every = max(1, rescore)
        for it, (ti, pi, pool) in enumerate(draws if ready else []):
            if it % every == 0:
                todo = torch.unique(torch.cat([d[2] for d in draws[it : it + every]]))
                feats = data.negatives[todo].float()
                neg_scores[todo] = self._score(feats, net, p.bfloat16 != "off")[1]
            hard = pool[neg_scores[pool].topk(min(p.hard_negatives, len(pool))).indices]
            self._set_training(net, True)
            n_ti = len(ti)
            batch = torch.cat(
                [data.transform_features[ti], data.positives[pi], data.negatives[hard]]
            ).float()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=p.bfloat16 == "training"):
                trans_logits, conf_logits = net(batch)
            trans_logits, conf_logits = trans_logits.float(), conf_logits.float()
            labels = data.transform_labels[ti]
            t_loss = F.cross_entropy(
                trans_logits[:n_ti].reshape(-1, trans_logits.shape[-1]), labels.reshape(-1)
            )
            conf_target = torch.cat(
                [torch.ones(len(pi), dtype=torch.int64), torch.zeros(len(hard), dtype=torch.int64)]
            )
            c_loss = F.cross_entropy(conf_logits[n_ti:], conf_target)
            opt.zero_grad(set_to_none=True)
            (t_loss + c_loss).backward()
            torch.nn.utils.clip_grad_norm_(params, p.grad_clip, foreach=True)
            opt.step()
            t_losses.append(float(t_loss.detach()))
            c_losses.append(float(c_loss.detach()))
        self._set_training(net, False)
        return UpdateTrace(
            reason=reason,
            memory=memory,  # type: ignore[arg-type]
            memory_frames=data.frames,
            transform_samples=n_t,
            positives=n_pos,
            negatives=n_neg,
            transform_losses=tuple(t_losses),
            confidence_losses=tuple(c_losses),
            seconds=time.perf_counter() - t0,
        )

    def _draw_batch(
        self, counts: tuple[int, int, int], transform_batch: int, anchors: tuple[int, int, int]
    ) -> _Draw:
        """Indices of one iteration: transformation samples, positives, negatives' pool."""
        p = self.params
        n_t, n_pos, n_neg = counts
        a_t, a_pos, a_neg = anchors
        if n_t == 0 or n_pos == 0 or n_neg == 0:
            empty = torch.empty(0, dtype=torch.int64)
            return empty, empty, empty
        half = p.confidence_batch // 2
        ti = self._rows(n_t, a_t, min(transform_batch, n_t), replace=False)
        pi = self._rows(n_pos, a_pos, half, replace=n_pos < half)
        pool = self._rows(n_neg, a_neg, min(p.hard_negative_pool, n_neg), replace=False)
        return ti, pi, pool

    def _rows(self, n: int, anchored: int, k: int, replace: bool) -> torch.Tensor:
        """``k`` of ``n`` rows; with ``anchor_share``, that share of them from the first
        ``anchored`` rows (the given boxes' samples) and the rest from the others."""
        rng = self._rng
        share = self.params.anchor_share
        if not share or not anchored or anchored >= n:
            return torch.from_numpy(rng.choice(n, k, replace=replace))
        k_a, rest = round(share * k), n - anchored
        given = rng.choice(anchored, k_a, replace=replace or anchored < k_a)
        others = anchored + rng.choice(rest, k - k_a, replace=replace or rest < k - k_a)
        return torch.from_numpy(np.concatenate([given, others]))


def _revisits(box: np.ndarray, visited: list[np.ndarray], sigma: float) -> bool:
    """True if ``box`` is within a quarter step of a box already visited on this frame."""
    tol = 0.25 * sigma * np.array([box[2], box[3], box[2], box[3]])
    return any(bool(np.all(np.abs(box - v) <= tol)) for v in visited)
