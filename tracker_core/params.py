"""Every online-tracking hyper-parameter, in one frozen dataclass.

Defaults are the thesis values (section numbers in the comments) or, where the thesis
defers to MDNet/ADNet, py-MDNet's public tracking options. Values chosen by us (marked
"ours") exist because the thesis is silent, because of the CPU budget, or because they
tracked better on data/train (issue 12: proposals, frame positives, failure updates,
search margin); ``proposals=0, frame_positives=0`` is the thesis' loop. Variants are made
with ``dataclasses.replace`` (or ``with_overrides``: ``timr track/eval --set KEY=VALUE``).
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass

from tracker_core.actions import SIGMA, Mode
from tracker_core.backbones import BACKBONES
from tracker_core.patches import BOX_CELL_STRIDE

#: TrackerParams.bfloat16's values, and what "auto" means on a CPU with native bfloat16.
BF16_MODES = ("auto", "off", "mining", "training")
BF16_AUTO = "training"
#: TrackerParams.trunk_bfloat16's values ("auto": "tail" where bfloat16 is native).
TRUNK_BF16_MODES = ("auto", "off", "tail")


@dataclass(frozen=True, slots=True)
class TrackerParams:
    mode: Mode = "mt"
    # --- refinement loop (3.5.1, Algorithm 1 lines 6-10)
    sigma: float = SIGMA  # step: 0.03 of the previous iteration's box
    max_iter: int = 20  # SPEC: default 20
    # ours: a loop that runs max_iter steps without a stop has wandered (a box shrinking
    # 3 % a step for 20 steps, then lost for good: data/train person11); True keeps the box
    # it started from (the proposals' estimate) and its score. False: the thesis, the box
    # the loop ended on.
    unconverged_fallback: bool = True
    # --- confidence and re-detection (3.5.5)
    confidence_threshold: float = 0.5  # failure when q <= 0.5
    # ours (issue 12 round 8): an accepted frame's samples enter the memories only when its
    # confidence is above this too (the thesis, py-MDNet: above ``confidence_threshold``).
    # A frame accepted at 0.56 whose box has slid onto the pole the target is passing
    # (data/train Jogging.2) is remembered as a positive, and the failure updates that
    # follow train on it until the target, reappearing, scores 0.
    memory_threshold: float = 0.5
    n_candidates: int = 256  # re-detection candidates
    candidate_trans: float = 0.6  # py-MDNet: gaussian, trans 0.6 x mean(w, h)
    candidate_scale: float = 1.05  # py-MDNet: scale factor 1.05
    candidate_trans_growth: float = 1.1  # py-MDNet: widen the search while failing ...
    candidate_trans_limit: float = 1.5  # ... up to 1.5
    # ours (issue 12 round 5): this share of the re-detection candidates is drawn at the
    # target's typical size (the median width and height of the boxes accepted since the
    # first frame, which counts) instead of the last box's. A box that collapsed onto a part
    # of the target (data/train Jogging.2: 5x15 for a 33x120 runner) or grew onto a
    # passer-by fails with a size no candidate can leave: +-5 % per frame. 0: py-MDNet.
    # 0.5 with init_wide_negatives 1000 (the round-5 defaults): data/train validation
    # targets 0.629 +- 0.025 against 0.570 +- 0.033 without (ahead on every seed),
    # data/eval 0.568 +- 0.015 against 0.551 +- 0.013 (3 seeds, docs/results.md, round 5).
    candidate_size_anchor: float = 0.5
    # ours (issue 12 round 16): a frame still lost after re-detection moves its box to the
    # best-scored box it found (the refined box or a candidate) when that scores at least
    # this; below it the box stays where the track was lost (py-MDNet). The frame still
    # fails (nothing is remembered, the velocity is forgotten), and the next re-detection
    # searches around the new box at ``candidate_trans`` again, as after a found target.
    # Above ``confidence_threshold``: off. Cross-validated on data/train (round 16): 0.3
    # level with the default on 6 seeds, 0.1 behind (it follows distractors); off.
    lost_follow: float = 1.0
    # --- candidate proposals before refining (ours, issue 12; 0 = the thesis: refine from
    # the last box; 4 held-out data/train sequences, full length, random-head lite0
    # network, seed 0: AUC 0.501 without, 0.560 with 64, see docs/results.md). The
    # Confidence-Net scores this many gaussian candidates around the last box (the box
    # itself among them) on the frame's shared map, and the refinement starts from the mean
    # of the best ``proposal_top`` (MDNet's estimate). Cheap: the candidates' features are
    # reads of the map, only conv4-fc9 run.
    proposals: int = 64
    proposal_trans: float = 0.6  # as candidate_trans (py-MDNet): std 0.3 x mean(w, h)
    proposal_scale: float = 1.05
    proposal_top: int = 5
    # ours (issue 12 round 7): the proposals (or, without them, the refinement) start from
    # the last box moved by this share of the target's velocity (an average of the centre's
    # steps between consecutive accepted frames, ``motion_smoothing`` the newest step's
    # weight, each step at most ``motion_max_step`` box sizes); the last box stays a
    # candidate. A failed or re-detected frame forgets the velocity. 0: the thesis (no
    # motion model), the default. 1.0 (round 7), 3 seeds, one thread: the data/train
    # validation targets 0.636 +- 0.042 against 0.625 +- 0.026 without (within the spread:
    # Human3 is a coin flip, 0.407 on one seed; the other nine +0.002), data/eval 0.555 +-
    # 0.033 against 0.572 +- 0.007 (Jumping lost on one seed: its target turns every 5-10
    # frames). 0.5: validation 0.619 +- 0.038 (docs/results.md, round 7).
    motion_prior: float = 0.0
    motion_smoothing: float = 0.5
    motion_max_step: float = 1.0
    # --- first frame (3.5.5)
    # conv4-fc9 are trained for 30 iterations in the thesis, from offline-trained conv4-fc5;
    # from a random conv4-fc5 (no offline training) 60 is what tracked (ours, see lr_init).
    init_iterations: int = 60
    init_transform_batch: int = 162  # 6 x 27 composite transformations per iteration
    init_transform_pool: int = 486  # ours: samples drawn once, batches drawn from them
    init_positives: int = 200  # ours (py-MDNet: 500); IoU >= 0.7
    init_negatives: int = 1000  # ours (py-MDNet: 5000); IoU <= 0.5 at the first frame
    init_negative_iou: float = 0.5  # SPEC: 0.5 at the first frame
    # ours (issue 12 round 5; py-MDNet draws half its first-frame negatives over the whole
    # image): this many more first-frame negatives, uniform within +-``init_wide_negative_trans``
    # box sizes, read from a second, wider region (``init_wide_region_px`` a side: first
    # frames only, where one larger trunk pass costs little). The near
    # ones reach +-1 box size only, so a similar object further off (the other runner of
    # Jogging, a passer-by) is first seen as a negative when it is already beside the
    # target. Shuffled in with the near ones (the memories keep a share of each). Given
    # boxes of later frames (learn_keyframes) draw the same share. 0: py-MDNet's near
    # half only; 1000 is a round-5 default (with candidate_size_anchor, which see).
    init_wide_negatives: int = 1000
    init_wide_negative_trans: float = 3.0
    init_wide_region_px: int = 640
    # ours (issue 14): boxes on a given frame known not to be the target (what an
    # annotator's correction replaced: ``initialize``'s and ``learn_keyframes``' rejected
    # boxes) each give this many negatives (the box and boxes overlapping it by IoU >=
    # ``positive_iou``; only those at IoU <= ``negative_iou`` with the target), first among
    # that frame's negatives, so the memories keep them. 0: rejected boxes are ignored.
    rejected_negatives: int = 50
    # --- per-frame samples stored in the memories (3.5.5)
    frame_negatives: int = 15  # 15 negatives per frame
    frame_transform_samples: int = 27  # ours: one grid sample per composite label
    # ours (issue 12): MDNet positives (IoU >= positive_iou) around the accepted box, stored
    # beside the visited boxes (the thesis' only positives, which trail the refinement path)
    frame_positives: int = 32
    # ours (issue 12 round 4): of the frame's negatives, up to this many are the most
    # target-like (Confidence-Net score) of ``frame_negative_pool`` drawn ones, the rest
    # random: a person beside the target enters the memories as a negative while the two
    # are apart. 0 (py-MDNet, all random) stays the default: 10 scored 0.609 +- 0.026 on
    # the data/train validation targets against 0.591 +- 0.006 (all of it on Human3) and
    # 0.547 +- 0.016 on data/eval against 0.551 +- 0.016, for ~2.5 ms a frame more
    # (round 4); added to the round-5 defaults, 0.600 +- 0.021 on validation against
    # 0.629 +- 0.025 without it, and tracking at 32 instead of 47 fps (docs/results.md).
    frame_hard_negatives: int = 0
    frame_negative_pool: int = 64
    positive_iou: float = 0.7  # SPEC: positives IoU >= 0.7
    negative_iou: float = 0.3  # SPEC: negatives IoU <= 0.3
    # --- memories and updates (3.5.3, Algorithm 1 lines 20-22)
    short_memory_frames: int = 20  # mem_S
    long_memory_frames: int = 1000  # mem_L
    long_memory_keep: float = 0.34  # ours: share of a frame's samples kept once it is old
    init_memory_positives: int = 50  # ours (py-MDNet n_pos_update): first-frame samples ...
    init_memory_negatives: int = 200  # ... put in the memories (py-MDNet n_neg_update)
    update_negative_trans: float = 2.0  # py-MDNet: per-frame negatives, uniform trans 2 ...
    update_negative_scale: float = 1.3  # ... and scale 1.3
    update_interval: int = 10  # s: long-memory update every 10 frames
    # ours (issue 12): while the target stays lost, a short-memory update on every failed
    # frame (Algorithm 1; 1 here) retrains on the same 20 frames again and again until
    # the Confidence-Net scores everything ~0 and re-detection cannot recover; >1 updates
    # on the first failed frame of a streak and then once every this many.
    failure_update_gap: int = 1
    # ours (issue 12 round 16): a failure update trains only if the short memory holds a
    # frame the last failure update did not (failed frames store no samples, so a streak's
    # later failures would retrain on the same data). Lost from frame 1 (data/train Skiing),
    # each such update pushed the first frame's samples further and the target's score on
    # the next frames, 0.18-0.48 at first, towards 0.
    # Cross-validated (round 16): level with the default on 6 seeds (+0.003); off.
    failure_update_fresh: bool = False
    # ours (issue 12 round 8): this share of every online update's batches (transformation
    # samples, positives, the negatives' pool) is drawn from the boxes that were given, not
    # estimated: the first frame's samples (and learn_keyframes' boxes), kept whole for the
    # whole sequence. Otherwise they fade: the first frame's samples are thinned to
    # ``long_memory_keep`` after 20 frames and are ~1 % of a long memory after 100, while
    # wrong boxes (an occluder, a passer-by) enter the memories as positives. 0: py-MDNet
    # (every row drawn from the memory alike).
    anchor_share: float = 0.0
    # ours (issue 12 round 9): a second opinion on accepted boxes from the model as the given
    # boxes left it (after initialize / learn_keyframes; it never trains again). The online
    # model can learn a distractor as the target and then score it 1.0 for hundreds of
    # frames (data/train Jogging.2: a passer-by scores 1.0 from frame 88 to the end, while
    # the first frame's model scores it ~0.25 and the real target, ~60 px away, ~0.95 and
    # the online model scores the target 1.0 too). While the reference model scores the
    # refined box below ``recheck_below``, every ``recheck_interval``-th such frame (the
    # first one included) scores ``recheck_candidates`` boxes at the target's typical size,
    # uniform within ``recheck_trans`` of its mean side around the box, with both models;
    # the box moves to the candidate the reference scores highest among those the online
    # model accepts, when the reference scores it at least ``recheck_accept``, it lies
    # elsewhere (IoU with the box < ``recheck_overlap``: one that overlaps confirms the box
    # and the doubt starts over), and ``recheck_sightings`` rechecks in a row found it there
    # (each find overlapping the last by ``recheck_overlap``); that frame stores no
    # samples. 0: off (the thesis). 3 since round 9: validation 0.661 +- 0.005 against
    # 0.625 +- 0.026 with 0 (1: 0.661 +- 0.006, at ~2x the cost; 5: 0.624, Jogging.2 lost
    # again), the same tracks on 10 of 11 targets and Jogging.2 held on all three
    # seeds; ~2.5 ms a frame on the tuning sequences (docs/results.md).
    recheck_interval: int = 3
    recheck_below: float = 0.5
    recheck_accept: float = 0.8
    recheck_candidates: int = 256
    recheck_trans: float = 2.0
    recheck_overlap: float = 0.3
    recheck_sightings: int = 2
    # ours (round 10, speed): after a recheck confirmed the box, this many doubted frames
    # pass without a search (the reference doubts correct boxes of targets whose look has
    # changed, person11 and Bird2, on most frames; each search there only confirms the box
    # again). 0: the next doubted frame searches (round 9). 9 (round 10): validation
    # tracks identical to 0's (and to 30's), recheck time 1.3 -> 0.8 ms a frame.
    recheck_confirm_wait: int = 9
    # ours (round 10): a target lost for a while may be anywhere in the frame, beyond the
    # re-detection's reach (data/train Human3: lost at frame ~60 for good, the target ~4
    # box sizes from the held box, where the online model scores it 1.00 and the reference
    # 0.84-1.00). On every ``wide_redetect_every``-th failed frame of a streak whose
    # re-detection failed too, a grid of boxes at the typical size, ``wide_redetect_step``
    # mean sides apart, over the frame within ``wide_redetect_span`` mean sides of the held
    # box (so its cost does not grow with the resolution) is scored by the reference model
    # (kept for this even with rechecks off) and, where it scores at least
    # ``recheck_accept``, by the online model; the best by the reference among those the
    # online model accepts becomes the box (that frame stores no samples). 0: off. 10
    # (round 10): validation 0.662 +- 0.013 against 0.657 +- 0.006 (Human3 seed 1 0.11 ->
    # 0.28, the other 32 tracks identical; over the whole frame 0.16, every 5th the same);
    # on data/eval it moved no box.
    wide_redetect_every: int = 10
    wide_redetect_step: float = 0.25
    wide_redetect_span: float = 8.0
    # ours (round 11): the grid's boxes are a quarter side apart at the typical size, and
    # the reference model is sharp: on data/train Human3 (seed 0) it scores the grid box
    # nearest the lost target (IoU 0.6-0.7) 0.0-0.5, below ``recheck_accept``. Around the
    # ``wide_refine_top`` grid boxes it scores highest, ``wide_refine_samples`` boxes
    # within a quarter side, 10 % of the size and of the aspect are scored too. 4
    # (round 11): validation 0.671 +- 0.011 against 0.662 +- 0.013 (Human3 0.155 -> 0.248,
    # 30 of the 33 tracks identical). 0: the grid alone (round 10).
    wide_refine_top: int = 4
    wide_refine_samples: int = 64
    # ours (speed): >0 trains every online update on a second thread, on a copy of conv4-fc9,
    # while tracking goes on with the current weights; a periodic update's weights take over
    # this many frames after its memory was collected, a failure update's on the next frame
    # (the weights it would have had in Algorithm 1). 0: each update runs on its frame.
    # 6: 31.9 fps instead of 25.7 on one torch thread (bench/speed_vs_csrt.py, 3 reps);
    # data/train tuning set, 3 seeds: AUC 0.560 +- 0.025 vs 0.576 +- 0.038 with 0 (within
    # the spread; docs/results.md). 8 (issue 12 round 3): once the trunk got faster, an
    # update (~160 ms) no longer fit in 6 frames and tracking waited for it: ratio to CSRT
    # 0.744 against 0.674 / 0.685 with 6 (same quiet session); tuning set 0.659 +- 0.014
    # against 0.671 +- 0.017 (within the spread).
    update_lag: int = 8
    update_iterations: int = 10  # 10 iterations per update
    transform_batch: int = 81  # balanced 81-sample Transformation-Net batches
    confidence_batch: int = 64  # 64-sample Confidence-Net batches ...
    hard_negative_pool: int = 256  # ... negatives scored from a pool (py-MDNet: 1024) ...
    hard_negatives: int = 32  # ... keeping the 32 most target-like
    # ours (speed): in online updates the pools of this many iterations are scored together,
    # with the weights of the first of them (py-MDNet: 1, every iteration); 10 = once per
    # update. The first frame starts from random heads, whose scores say nothing after a few
    # iterations: it keeps py-MDNet's per-iteration scoring (init_hard_negative_rescore).
    hard_negative_rescore: int = 10
    init_hard_negative_rescore: int = 1
    # ours (round 10, speed): online training's matrix products in bfloat16 where the CPU
    # multiplies it natively (AVX512-BF16 or AMX: ~3x faster than MKL's float32 here).
    # "mining": the hard-negative pools are scored in bfloat16 (only their ranking counts);
    # "training": the SGD steps' forward and backward too (mixed precision: the weights
    # and their updates stay float32); "off": float32 everywhere; "auto": BF16_AUTO on such
    # a CPU, "off" elsewhere (the tracker resolves it: its params, and a trace header,
    # record what ran). Tracking's own scores are float32 in every mode. Round 10: the
    # update thread 9.5-9.9 -> 6.0-6.6 ms a frame, ratio to CSRT 0.57 -> 0.61-0.64;
    # validation 0.657 +- 0.006 against 0.661 +- 0.005 in float32, data/eval MT +0.014, ST
    # -0.019 (a change of float sums, of no sign we can tell).
    bfloat16: str = "auto"
    # ours (round 11, speed): float32 scoring of 4 boxes or more (the proposals, rechecks,
    # re-detection, mining) on oneDNN's GEMM instead of MKL's (network.linear): ~2x faster
    # on this AMD machine from 8 rows up, the sums different in the last bits.
    onednn_scoring: bool = True
    # ours (round 11, speed): "tail": the trunk's blocks after its first tap (Lite0 stages
    # 4-5, the stride-16 map) in bfloat16, the stride-8 map in float32; "off": all float32;
    # "auto": "tail" where the CPU multiplies bfloat16 natively (as ``bfloat16``). The
    # stride-16 map is ~1.4 % off in relative norm (the whole trunk in bfloat16: 8 %); the
    # trunk 7.2 -> 6.2 ms a frame, ratio to CSRT 0.71-0.72 -> 0.75-0.81 (same sessions);
    # validation 0.665 +- 0.019 against 0.671 +- 0.011 (within the spread); data/eval
    # after the choice MT 0.575 +- 0.012 against 0.586 +- 0.002, ST 0.571 +- 0.021 against
    # 0.556 +- 0.013 (a change of features, of no sign we can tell).
    trunk_bfloat16: str = "auto"
    # --- optimiser (3.5.5): SGD, momentum 0.9, weight decay 0.0005, lr 0.001. The first
    # frame uses 0.002 for 60 iterations (ours): a random conv4-fc5 has to learn from scratch
    # there (0.001/30 left the heads near chance, 0.005 was unstable on small targets);
    # updates at 0.005 made later frames diverge on synthetic sequences, 0.001 did not.
    lr_init: float = 0.002
    lr_update: float = 0.001
    head_lr_multiplier: float = 10.0  # py-MDNet: fc6 x10 (here fc6-fc9)
    momentum: float = 0.9
    weight_decay: float = 0.0005
    grad_clip: float = 10.0  # py-MDNet
    # --- bounding-box regression (ours, issue 12 round 6; MDNet's, tracker_core.regression)
    # >0: a ridge regression from a box's cell features to the target's offsets (centre
    # shift, log width and height ratios) is fitted on this many samples around the first
    # frame's box (IoU >= 0.6, widths and heights jittered on their own) and applied to
    # every accepted frame's box. The refinement keeps the first box's aspect ratio and
    # moves in 3 % steps; the regression can change both. 0: off (the thesis). 1000 (round
    # 6): the data/train validation targets, 3 seeds, one thread, the same tracks (the
    # samples have their own random stream): 0.625 +- 0.026 against 0.612 +- 0.024 without,
    # ahead on every seed; with feedback 0.598 +- 0.021. data/eval 0.572 +- 0.007 against
    # 0.563 +- 0.005 (docs/results.md, round 6).
    bbox_regression_samples: int = 1000
    bbox_regression_alpha: float = 1000.0  # ridge weight (py-MDNet: 1000)
    bbox_regression_max_offset: float = 0.5  # per-component clip of a predicted offset
    # False (py-MDNet): the regressed box is the frame's result (``FrameTrace.box``) but the
    # next frame searches from the refined one (``FrameTrace.tracked_box``); True: from the
    # regressed one, so its aspect ratio carries on.
    bbox_regression_feedback: bool = False
    # --- shared features (ours: see tracker_core.patches)
    cell_stride: float = BOX_CELL_STRIDE  # conv3 cells on the box edges (patches.py)
    # room (x stride input px) for the box to move within a frame, around what the frame's
    # first boxes (the proposals) span. 3 (ours): data/train tuning set, trained MT model,
    # 3 seeds: AUC 0.628 +- 0.044 vs 0.623 +- 0.036 with 6, and a ~25 % smaller region pass
    search_margin_cells: int = 3
    max_region_px: int = 427  # cap of a search region side, input pixels
    # ours: 1 maps the box's crop window onto 107 region pixels. 0.75 (issue 12 round 2):
    # the shipped models are trained at 0.75 (timr train --region-scale 0.75); on the
    # held-out data/train tuning set, 3 seeds, the MT model trained and tracked at 0.75
    # scored 0.671 +- 0.017 against 0.570 +- 0.008 at 1, with a ~0.56x region pass.
    # A model must track at the scale it was trained at (0.75 on a model trained at 1 lost).
    region_scale: float = 0.75

    def __post_init__(self) -> None:
        if self.mode not in ("mt", "st"):
            raise ValueError(f"mode must be 'mt' or 'st', got {self.mode!r}")
        if self.max_iter < 1:
            raise ValueError("max_iter must be >= 1")
        if not 0.0 < self.confidence_threshold < 1.0:
            raise ValueError("confidence_threshold must be in (0, 1)")
        if not 0.0 < self.memory_threshold < 1.0:
            raise ValueError("memory_threshold must be in (0, 1)")
        if self.proposals < 0 or (self.proposals and not 1 <= self.proposal_top <= self.proposals):
            raise ValueError("proposals must be >= 0 and 1 <= proposal_top <= proposals")
        if not 0.0 <= self.candidate_size_anchor <= 1.0:
            raise ValueError("candidate_size_anchor must be in [0, 1]")
        if self.motion_prior < 0 or not 0.0 < self.motion_smoothing <= 1.0:
            raise ValueError("motion_prior must be >= 0 and motion_smoothing in (0, 1]")
        if self.init_wide_negatives < 0:
            raise ValueError("init_wide_negatives must be >= 0")
        if self.rejected_negatives < 0:
            raise ValueError("rejected_negatives must be >= 0")
        if self.bbox_regression_samples < 0 or self.bbox_regression_alpha <= 0:
            raise ValueError("bbox_regression_samples must be >= 0 and its alpha > 0")
        if self.frame_hard_negatives < 0:
            raise ValueError("frame_hard_negatives must be >= 0")
        if self.frame_negative_pool < self.frame_negatives:
            raise ValueError("frame_negative_pool must be >= frame_negatives")
        if self.update_lag < 0:
            raise ValueError("update_lag must be >= 0")
        if self.failure_update_gap < 1:
            raise ValueError("failure_update_gap must be >= 1")
        if not 0.0 <= self.anchor_share < 1.0:
            raise ValueError("anchor_share must be in [0, 1)")
        if self.recheck_interval < 0 or self.recheck_candidates < 1 or self.recheck_trans <= 0:
            raise ValueError(
                "recheck_interval must be >= 0, recheck_candidates >= 1, recheck_trans > 0"
            )
        if not all(0.0 < v < 1.0 for v in (self.recheck_below, self.recheck_accept)):
            raise ValueError("recheck_below and recheck_accept must be in (0, 1)")
        if not 0.0 < self.recheck_overlap <= 1.0 or self.recheck_sightings < 1:
            raise ValueError("recheck_overlap must be in (0, 1] and recheck_sightings >= 1")
        if self.recheck_confirm_wait < 0:
            raise ValueError("recheck_confirm_wait must be >= 0")
        if self.wide_refine_top < 0 or self.wide_refine_samples < 1:
            raise ValueError("wide_refine_top must be >= 0 and wide_refine_samples >= 1")
        if (
            self.wide_redetect_every < 0
            or min(self.wide_redetect_step, self.wide_redetect_span) <= 0
        ):
            raise ValueError(
                "wide_redetect_every must be >= 0, wide_redetect_step and wide_redetect_span > 0"
            )
        if self.hard_negative_rescore < 1 or self.init_hard_negative_rescore < 1:
            raise ValueError("hard_negative_rescore and init_hard_negative_rescore must be >= 1")
        if self.bfloat16 not in BF16_MODES:
            raise ValueError(f"bfloat16 must be one of {', '.join(BF16_MODES)}")
        if self.trunk_bfloat16 not in TRUNK_BF16_MODES:
            raise ValueError(f"trunk_bfloat16 must be one of {', '.join(TRUNK_BF16_MODES)}")


def bf16_native() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX512-BF16 or AMX), where it is ~3x
    faster than float32; elsewhere it is emulated and slower (TrackerParams.bfloat16)."""
    import torch

    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # pragma: no cover - torch-version guard
        return False


def resolve_precision(params: TrackerParams) -> TrackerParams:
    """``params`` with ``bfloat16`` and ``trunk_bfloat16`` "auto" replaced by what this CPU
    runs (BF16_AUTO and "tail" where it multiplies bfloat16 natively, "off" elsewhere):
    what a trace header and an evaluation's settings record."""
    if "auto" not in (params.bfloat16, params.trunk_bfloat16):
        return params
    native = bf16_native()
    bfloat16, trunk = params.bfloat16, params.trunk_bfloat16
    if bfloat16 == "auto":
        bfloat16 = BF16_AUTO if native else "off"
    if trunk == "auto":
        trunk = "tail" if native else "off"
    return dataclasses.replace(params, bfloat16=bfloat16, trunk_bfloat16=trunk)


#: A parameter's value as JSON and ``--set`` carry it, and its JSON Schema type name.
ParamValue = bool | int | float | str
JSON_TYPES: dict[type, str] = {bool: "boolean", int: "integer", float: "number", str: "string"}
#: Fields a run's overrides may not set: the mode comes from the run (its tracker).
FIXED_FIELDS = frozenset({"mode"})


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict[str, ParamValue]:
    """``KEY=VALUE`` items (``--set``), each value typed by its field's default: bool from
    true/false/1/0, int, float or text. Raises ValueError for an unknown key or a value of
    the wrong type."""
    defaults = TrackerParams()
    names = set(_names())
    changes: dict[str, ParamValue] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        if key not in names:
            raise ValueError(f"--set {item!r}: {_unknown(key)}")
        current, text = getattr(defaults, key), text.strip()
        try:
            if isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                changes[key] = text.lower() in ("true", "1")
            elif isinstance(current, int):
                changes[key] = int(text)
            elif isinstance(current, float):
                changes[key] = float(text)
            else:
                changes[key] = text
        except ValueError:
            raise ValueError(f"--set {item!r}: {key} takes {_kind(current)}") from None
    return changes


def _kind(value: object) -> str:
    return {bool: "true or false", int: "an integer", float: "a number"}.get(
        type(value), "a string"
    )


def _unknown(key: str, fixed: frozenset[str] = frozenset()) -> str:
    """The error for an unknown name: the closest known one, else all of them."""
    names = _names(fixed)
    close = difflib.get_close_matches(key, names, n=1)
    if close:
        return f"unknown tracker parameter {key!r} (did you mean {close[0]}?)"
    return f"unknown tracker parameter {key!r}; known: {', '.join(names)}"


def _names(exclude: frozenset[str] = frozenset()) -> list[str]:
    return sorted(f.name for f in dataclasses.fields(TrackerParams) if f.name not in exclude)


def with_changes(
    params: TrackerParams, changes: Mapping[str, object], fixed: frozenset[str] = frozenset()
) -> TrackerParams:
    """``params`` with ``changes`` (values as JSON decodes them) applied, checked field by
    field: a field's name outside ``fixed``, the field's type (an int is a float too, a
    bool is never a number, a float is finite) and the ranges ``TrackerParams`` checks.
    Raises ValueError naming the offending field."""
    typed: dict[str, ParamValue] = {}
    names = set(_names())
    for key, value in changes.items():
        if key in fixed:
            raise ValueError(f"{key} is the run's own setting, not a parameter to change")
        if key not in names:
            raise ValueError(_unknown(key, fixed))
        current = getattr(params, key)
        if isinstance(current, bool):
            ok = isinstance(value, bool)
        elif isinstance(current, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(current, float):
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            ok = ok and math.isfinite(value)  # type: ignore[arg-type]
            value = float(value) if ok else value  # type: ignore[arg-type]
        else:
            ok = isinstance(value, str)
        if not ok:
            raise ValueError(f"{key} takes {_kind(current)}, got {value!r}")
        typed[key] = value  # type: ignore[assignment]
    return dataclasses.replace(params, **typed)  # type: ignore[arg-type]


def with_overrides(params: TrackerParams, items: list[str] | tuple[str, ...]) -> TrackerParams:
    """``params`` with ``KEY=VALUE`` overrides (``timr track/eval --set``), typed by the field.

    Raises ValueError naming the known fields for an unknown key or a value of the wrong type,
    or the range a value breaks.
    """
    return with_changes(params, parse_overrides(items))


def add_variant_arguments(
    parser: argparse.ArgumentParser, threads_help: str = "torch threads"
) -> None:
    """The command-line options that pick a TIMR variant (``timr track/eval``, the VOT
    server): the trunk under 'random' weights, parameter overrides, the thread count."""
    parser.add_argument(
        "--backbone",
        choices=tuple(BACKBONES),
        default=None,
        help="trunk under --weights random (default: the shipped models'); "
        "a checkpoint names its own",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a tracker parameter (tracker_core.params.TrackerParams); repeatable",
    )
    parser.add_argument("--threads", type=int, default=None, help=threads_help)
