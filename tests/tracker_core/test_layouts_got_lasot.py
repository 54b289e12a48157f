"""GOT-10k and LaSOT layouts on tiny fake copies: detection, box conventions, absent frames,
nested dataset roots."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from tracker_core.datasets import (
    Layout,
    SequenceError,
    detect_layout,
    find_sequences,
    load_sequences,
)

H, W = 24, 32
NAN = [np.nan] * 4


def _images(folder: Path, n: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        frame = np.full((H, W, 3), 10 * i, np.uint8)
        cv2.imwrite(str(folder / f"{i + 1:08d}.jpg"), frame)


def _text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="ascii")
    return path


def _got10k(
    folder: Path,
    boxes: list[str],
    n_images: int,
    *,
    absence: list[int] | None = None,
    cover: list[int] | None = None,
) -> Path:
    """A GOT-10k sequence folder: frames next to groundtruth.txt and the label files."""
    _images(folder, n_images)
    _text(folder / "groundtruth.txt", "\n".join(boxes) + "\n")
    if absence is not None:
        _text(folder / "absence.label", "".join(f"{v}\n" for v in absence))
    if cover is not None:
        _text(folder / "cover.label", "".join(f"{v}\n" for v in cover))
        _text(folder / "cut_by_image.label", "0\n" * len(cover))
        _text(folder / "meta_info.ini", "[METAINFO]\nobject_class: cat\nresolution: (32, 24)\n")
    return folder


def _lasot(folder: Path, boxes: list[str], *, occlusion: str, out_of_view: str) -> Path:
    _images(folder / "img", len(boxes))
    _text(folder / "groundtruth.txt", "\n".join(boxes) + "\n")
    _text(folder / "full_occlusion.txt", occlusion)
    _text(folder / "out_of_view.txt", out_of_view)
    _text(folder / "nlp.txt", "white cat running on the grass\n")
    return folder


# --------------------------------------------------------------------------- GOT-10k


def test_got10k_val_boxes_as_is_absent_and_uncovered_frames_nan(tmp_path: Path) -> None:
    seq_dir = _got10k(
        tmp_path / "val" / "GOT-10k_Val_000001",
        ["1.5,2,10,12", "2,3,10,12", "3,4,10,12", "4,5,10,12"],
        4,
        absence=[0, 1, 0, 0],
        cover=[8, 0, 0, 5],  # frame 2: not absent but nothing visible
    )
    assert detect_layout(seq_dir) is Layout.GOT10K
    (seq,) = load_sequences(seq_dir)
    assert seq.name == "GOT-10k_Val_000001" and len(seq) == 4
    np.testing.assert_array_equal(
        seq.groundtruth, [[1.5, 2, 10, 12], NAN, NAN, [4, 5, 10, 12]]
    )  # 0-based as stored: nothing subtracted
    assert (seq.width, seq.height) == (W, H)


def test_got10k_test_split_has_first_box_only(tmp_path: Path) -> None:
    # Test-split folders have no label files: recognised by their name.
    seq_dir = _got10k(tmp_path / "test" / "GOT-10k_Test_000007", ["5,6,7,8"], 5)
    assert detect_layout(seq_dir) is Layout.GOT10K
    (seq,) = load_sequences(seq_dir)
    assert len(seq) == 5  # every image is a frame, not just the annotated prefix
    np.testing.assert_array_equal(seq.groundtruth[0], [5, 6, 7, 8])
    assert np.isnan(seq.groundtruth[1:]).all()


def test_got10k_markers_without_the_usual_name(tmp_path: Path) -> None:
    seq_dir = _got10k(tmp_path / "my_clip", ["1,1,4,4"] * 3, 3, absence=[0, 0, 1])
    assert detect_layout(seq_dir) is Layout.GOT10K
    assert np.isnan(load_sequences(seq_dir)[0].groundtruth[2]).all()


def test_plain_vot_folder_is_still_vot(tmp_path: Path) -> None:
    seq_dir = tmp_path / "clip"
    _images(seq_dir, 3)
    _text(seq_dir / "groundtruth.txt", "1,1,4,4\n")
    assert detect_layout(seq_dir) is Layout.VOT
    assert len(load_sequences(seq_dir)[0]) == 1  # VOT keeps the annotated prefix


def test_got10k_root_with_splits_is_searched(tmp_path: Path) -> None:
    for split, names in {
        "train": ["GOT-10k_Train_000002", "GOT-10k_Train_000001"],
        "val": ["GOT-10k_Val_000001"],
    }.items():
        for name in names:
            _got10k(tmp_path / split / name, ["1,1,4,4"] * 2, 2, absence=[0, 0], cover=[8, 8])
        _text(tmp_path / split / "list.txt", "\n".join(sorted(names)) + "\n")
    _got10k(tmp_path / "test" / "GOT-10k_Test_000001", ["1,1,4,4"], 3)
    names = [s.name for s in find_sequences(tmp_path)]
    assert names == [
        "GOT-10k_Test_000001",
        "GOT-10k_Train_000001",
        "GOT-10k_Train_000002",
        "GOT-10k_Val_000001",
    ]
    assert [s.name for s in find_sequences(tmp_path / "val")] == ["GOT-10k_Val_000001"]
    assert find_sequences(tmp_path, max_depth=1) == []


# --------------------------------------------------------------------------- LaSOT


def test_lasot_one_based_occluded_and_out_of_view_frames_nan(tmp_path: Path) -> None:
    seq_dir = _lasot(
        tmp_path / "cat" / "cat-3",
        ["11,21,5,6", "12,22,5,6", "13,23,5,6", "14,24,5,6"],
        occlusion="0,1,0,0",  # one line, comma separated, as LaSOT ships it
        out_of_view="0\n0\n0\n1\n",  # one a line reads the same
    )
    assert detect_layout(seq_dir) is Layout.LASOT
    (seq,) = load_sequences(seq_dir)
    assert seq.name == "cat-3"
    np.testing.assert_array_equal(seq.groundtruth, [[10, 20, 5, 6], NAN, [12, 22, 5, 6], NAN])


def test_lasot_root_with_class_folders(tmp_path: Path) -> None:
    for cls, k in [("zebra", 1), ("airplane", 2), ("airplane", 1)]:
        _lasot(tmp_path / cls / f"{cls}-{k}", ["1,1,3,3"] * 2, occlusion="0,0", out_of_view="0,0")
    _text(tmp_path / "testing_set.txt", "airplane-1\n")
    names = [s.name for s in find_sequences(tmp_path)]
    assert names == ["airplane-1", "airplane-2", "zebra-1"]


def test_lasot_without_label_files_reads_as_tc128(tmp_path: Path) -> None:
    seq_dir = tmp_path / "cat-1"
    _images(seq_dir / "img", 2)
    _text(seq_dir / "groundtruth.txt", "11,21,5,6\n12,22,5,6\n")
    assert detect_layout(seq_dir) is Layout.TC128
    np.testing.assert_array_equal(load_sequences(seq_dir)[0].groundtruth[0], [10, 20, 5, 6])


def test_label_count_mismatch_is_padded_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    seq_dir = _lasot(tmp_path / "cat-1", ["1,1,3,3"] * 3, occlusion="0,1", out_of_view="0,0,0,0,1")
    with caplog.at_level(logging.WARNING):
        (seq,) = load_sequences(seq_dir)
    assert np.isnan(seq.groundtruth).all(axis=1).tolist() == [False, True, False]
    assert "labels for 3 frames" in caplog.text


def test_malformed_label_file_names_the_file(tmp_path: Path) -> None:
    seq_dir = _lasot(tmp_path / "cat-1", ["1,1,3,3"] * 2, occlusion="0,x", out_of_view="0,0")
    with pytest.raises(SequenceError, match="full_occlusion.txt"):
        load_sequences(seq_dir)


def test_got10k_empty_groundtruth_is_an_error(tmp_path: Path) -> None:
    seq_dir = tmp_path / "GOT-10k_Test_000001"
    _images(seq_dir, 2)
    _text(seq_dir / "groundtruth.txt", "")
    with pytest.raises(SequenceError, match="no boxes"):
        load_sequences(seq_dir)
