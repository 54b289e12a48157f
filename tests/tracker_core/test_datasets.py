"""Sequence readers: every layout on tiny fake sequences, videos, box files, the real data."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from tracker_core.datasets import (
    ArrayFrames,
    Layout,
    Sequence,
    SequenceError,
    VideoFrames,
    detect_layout,
    find_sequences,
    list_images,
    load_sequences,
    load_video,
    read_boxes,
    read_otb_boxes,
    write_otb_boxes,
)
from tracker_core.synthetic import write_video

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"

H, W = 24, 32


def _rgb(i: int) -> np.ndarray:
    """Frame ``i`` of a fake sequence: channels differ (catches BGR/RGB mix-ups)."""
    frame = np.zeros((H, W, 3), np.uint8)
    frame[..., 0] = 10 * i
    frame[..., 1] = 100
    frame[..., 2] = 200
    return frame


def _images(folder: Path, n: int, *, names: list[str] | None = None, ext: str = ".png") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names or [f"{k + 1:04d}{ext}" for k in range(n)]):
        cv2.imwrite(str(folder / name), cv2.cvtColor(_rgb(i), cv2.COLOR_RGB2BGR))


def _text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text.encode("ascii"))  # bytes as given: CRLF, no final newline
    return path


def _only(path: Path) -> Sequence:
    sequences = load_sequences(path)
    assert len(sequences) == 1
    return sequences[0]


# --------------------------------------------------------------------------- layouts


def test_otb_tabs_crlf_no_final_newline(tmp_path: Path) -> None:
    seq_dir = tmp_path / "Seq"
    _images(seq_dir / "img", 3)
    _text(seq_dir / "groundtruth_rect.txt", "11\t21\t5\t6\r\n12\t22\t5\t6\r\n13,23 5\t6")
    assert detect_layout(seq_dir) is Layout.OTB
    seq = _only(seq_dir)
    assert seq.name == "Seq" and len(seq) == 3 and seq.has_groundtruth
    np.testing.assert_array_equal(seq.groundtruth, [[10, 20, 5, 6], [11, 21, 5, 6], [12, 22, 5, 6]])
    assert seq.groundtruth.dtype == np.float64
    assert (seq.width, seq.height) == (W, H)
    np.testing.assert_array_equal(seq.frame(2), _rgb(2))
    assert [i for i, _ in seq.iter_frames(1)] == [1, 2]


def test_otb_two_targets_ignore_plain_file(tmp_path: Path) -> None:
    seq_dir = tmp_path / "Jog"
    _images(seq_dir / "img", 2)
    _text(seq_dir / "groundtruth_rect.txt", "99,99,9,9\n99,99,9,9\n")
    _text(seq_dir / "groundtruth_rect.2.txt", "5,5,2,2\n6,6,2,2\n")
    _text(seq_dir / "groundtruth_rect.1.txt", "1,1,3,3\n2,2,3,3\n")
    first, second = load_sequences(seq_dir)
    assert (first.name, second.name) == ("Jog.1", "Jog.2")
    np.testing.assert_array_equal(first.groundtruth[:, 0], [0, 1])
    np.testing.assert_array_equal(second.groundtruth[:, 0], [4, 5])


@pytest.mark.parametrize(("n_boxes", "n_images", "expected"), [(2, 4, 2), (5, 3, 3), (3, 3, 3)])
def test_box_and_image_counts(tmp_path: Path, n_boxes: int, n_images: int, expected: int) -> None:
    _images(tmp_path / "S" / "img", n_images)
    _text(tmp_path / "S" / "groundtruth_rect.txt", "".join(f"{k},1,4,4\n" for k in range(n_boxes)))
    seq = _only(tmp_path / "S")
    assert len(seq) == expected
    assert len(seq.source) == n_images
    assert [i for i, _ in seq.iter_frames()] == list(range(expected))
    with pytest.raises(IndexError):
        seq.frame(expected)


def test_grayscale_images_become_rgb(tmp_path: Path) -> None:
    folder = tmp_path / "Gray" / "img"
    folder.mkdir(parents=True)
    gray = np.tile(np.arange(W, dtype=np.uint8) * 7, (H, 1))
    cv2.imwrite(str(folder / "0001.png"), gray)
    cv2.imwrite(str(folder / "0002.jpg"), gray)
    _text(tmp_path / "Gray" / "groundtruth_rect.txt", "1,1,4,4\n1,1,4,4\n")
    seq = _only(tmp_path / "Gray")
    for i in range(2):
        frame = seq.frame(i)
        assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
        assert (frame[..., 0] == frame[..., 1]).all() and (frame[..., 1] == frame[..., 2]).all()
    np.testing.assert_array_equal(seq.frame(0)[..., 0], gray)


def test_vot_polygons_nan_rows_and_sequence_file(tmp_path: Path) -> None:
    seq_dir = tmp_path / "yam"
    _images(seq_dir / "color", 4, names=[f"{k:08d}.jpg" for k in range(1, 5)])
    _text(seq_dir / "sequence", "name=yam\nfps=30\nformat=default\nchannels.color=color/%08d.jpg\n")
    _text(
        seq_dir / "groundtruth.txt",
        "10,20,30,20,30,40,10,40\nnan,nan,nan,nan\nNaN,NaN,NaN,NaN,NaN,NaN,NaN,NaN\n1.5,2.5,3,4\n\n",
    )
    assert detect_layout(seq_dir) is Layout.VOT
    seq = _only(seq_dir)
    expected = [[10, 20, 20, 20], [np.nan] * 4, [np.nan] * 4, [1.5, 2.5, 3, 4]]  # 0-based
    np.testing.assert_array_equal(seq.groundtruth, expected)
    assert seq.has_groundtruth


def test_vot_rotated_polygon_gives_bounding_box(tmp_path: Path) -> None:
    _images(tmp_path / "rot" / "color", 1)
    _text(tmp_path / "rot" / "groundtruth.txt", "20 10 30 20 20 30 10 20")
    np.testing.assert_array_equal(_only(tmp_path / "rot").groundtruth, [[10, 10, 20, 20]])


def test_vot_images_in_root_four_values(tmp_path: Path) -> None:
    seq_dir = tmp_path / "flat"
    _images(seq_dir, 2, ext=".jpg")
    _text(seq_dir / "groundtruth.txt", "0,0,5,5\n1,1,5,5\n")
    assert detect_layout(seq_dir) is Layout.VOT
    np.testing.assert_array_equal(_only(seq_dir).groundtruth[:, :2], [[0, 0], [1, 1]])


@pytest.mark.parametrize("gt_name", ["groundtruth.txt", "Logo_gt.txt"])
def test_tc128_is_one_based(tmp_path: Path, gt_name: str) -> None:
    seq_dir = tmp_path / "Logo"
    _images(seq_dir / "img", 2)
    _text(seq_dir / gt_name, "421.50,118.00,89.50,55.50\n418.00,117.00,89.50,56.00\n")
    assert detect_layout(seq_dir) is Layout.TC128
    np.testing.assert_array_equal(_only(seq_dir).groundtruth[0], [420.5, 117.0, 89.5, 55.5])


def test_uav123_reads_like_otb_with_nan_rows(tmp_path: Path) -> None:
    seq_dir = tmp_path / "boat1"
    _images(seq_dir / "img", 3, names=[f"{k:06d}.jpg" for k in range(1, 4)])
    _text(
        seq_dir / "groundtruth_rect.txt", "196.50,164.00,77.50,159.50\nNaN,NaN,NaN,NaN\n1,1,2,2\n"
    )
    assert detect_layout(seq_dir) is Layout.OTB
    seq = _only(seq_dir)
    np.testing.assert_array_equal(seq.groundtruth[0], [195.5, 163.0, 77.5, 159.5])
    assert np.isnan(seq.groundtruth[1]).all()


def test_image_folder_without_groundtruth(tmp_path: Path) -> None:
    _images(tmp_path / "frames", 3, names=["f1.png", "f10.png", "f2.png"])
    assert detect_layout(tmp_path / "frames") is Layout.IMAGES
    seq = _only(tmp_path / "frames")
    assert not seq.has_groundtruth and seq.groundtruth.shape == (3, 4)
    # natural order: f1, f2, f10 (frame values were written in listing order f1, f10, f2)
    assert [p.name for p in list_images(tmp_path / "frames")] == ["f1.png", "f2.png", "f10.png"]
    np.testing.assert_array_equal(seq.frame(1), _rgb(2))


def test_hidden_files_are_not_frames(tmp_path: Path) -> None:
    _images(tmp_path / "S" / "img", 2)
    _text(tmp_path / "S" / "img" / "._0001.png", "resource fork")
    _text(tmp_path / "S" / "groundtruth_rect.txt", "1,1,2,2\n1,1,2,2\n")
    assert len(_only(tmp_path / "S").source) == 2


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("content", "why"),
    [
        ("1,1,2,2\n1,2,3\n", "got 3"),
        ("1,1,2,2\n1,2,x,4\n", "x"),
        ("1,1,2,2\n\n1,1,2,2\n", "empty line"),
        ("1,1,2,2\n1,2,3,4,5,6,7,8\n", "got 8"),
        ("1,1,2,2\n1,inf,2,2\n", "infinite"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path: Path, content: str, why: str) -> None:
    _images(tmp_path / "S" / "img", 3)
    gt = _text(tmp_path / "S" / "groundtruth_rect.txt", content)
    with pytest.raises(SequenceError, match=why) as info:
        load_sequences(tmp_path / "S")
    assert f"{gt}:2:" in str(info.value)


def test_trailing_blank_lines_are_ignored(tmp_path: Path) -> None:
    gt = _text(tmp_path / "gt.txt", "1,1,2,2\r\n2,2,2,2\r\n\r\n  \n\n")
    assert read_otb_boxes(gt).shape == (2, 4)


def test_empty_box_file_is_an_error(tmp_path: Path) -> None:
    _images(tmp_path / "S" / "img", 2)
    _text(tmp_path / "S" / "groundtruth_rect.txt", "\n")
    with pytest.raises(SequenceError, match="no boxes"):
        load_sequences(tmp_path / "S")


@pytest.mark.parametrize(
    "content", [b"", b"not a video at all", bytes(np.random.default_rng(0).integers(0, 256, 4096))]
)
@pytest.mark.parametrize("suffix", [".mp4", ".avi"])
def test_corrupt_video_raises_with_path(tmp_path: Path, content: bytes, suffix: str) -> None:
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(content)
    with pytest.raises(SequenceError) as info:
        load_sequences(path)
    assert str(path) in str(info.value)


def test_truncated_video_raises_or_keeps_decodable_prefix(tmp_path: Path) -> None:
    path = tmp_path / "v.mp4"
    write_video(_noise_frames(12), path)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    try:
        seq = _only(cut)
    except SequenceError as exc:
        assert str(cut) in str(exc)
    else:
        assert 0 < len(seq) <= 12 and seq.frame(len(seq) - 1).shape == (H, W, 3)


@pytest.mark.parametrize("make", ["empty", "text_only", "nested"])
def test_not_a_sequence(tmp_path: Path, make: str) -> None:
    folder = tmp_path / "x"
    folder.mkdir()
    if make == "text_only":
        _text(folder / "groundtruth_rect.txt", "1,1,2,2\n")
    elif make == "nested":
        _images(folder / "inner" / "img", 1)
    assert detect_layout(folder) is None
    with pytest.raises(SequenceError, match="not a sequence"):
        load_sequences(folder)


def test_missing_path_and_non_video_file(tmp_path: Path) -> None:
    with pytest.raises(SequenceError, match="no such"):
        load_sequences(tmp_path / "nope")
    with pytest.raises(SequenceError, match="not a video"):
        load_sequences(_text(tmp_path / "notes.txt", "hi"))


def test_find_sequences_skips_non_sequences_sorted(tmp_path: Path) -> None:
    for name in ("b", "A", "c"):
        _images(tmp_path / name / "img", 2)
        _text(tmp_path / name / "groundtruth_rect.txt", "1,1,2,2\n1,1,2,2\n")
    (tmp_path / "empty").mkdir()
    _images(tmp_path / ".hidden" / "img", 1)
    _text(tmp_path / "anno" / "list.txt", "A\nb\n")
    _text(tmp_path / "README.md", "# data")
    write_video(_noise_frames(3), tmp_path / "clip.mp4")
    assert [s.name for s in find_sequences(tmp_path)] == ["A", "b", "c", "clip"]
    with pytest.raises(SequenceError):
        find_sequences(tmp_path / "README.md")


# --------------------------------------------------------------------------- box files


def test_otb_write_read_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    boxes = np.concatenate(
        [
            rng.uniform(-50, 700, (200, 4)),
            [[0.1, 0.2, 0.3, 1e-9], [1e-30, -1e-300, 5e300, 2.5], [np.nan] * 4, [0, 0, 1, 1]],
            [[1.0, np.nan, 3.0, 4.0], [np.nextafter(1.0, 2.0), -0.9999999999999999, 7, 7]],
        ]
    )
    path = tmp_path / "gt.txt"
    write_otb_boxes(path, boxes)
    back = read_otb_boxes(path)
    expected = boxes.copy()
    expected[np.isnan(boxes).any(axis=1)] = np.nan
    np.testing.assert_array_equal(back, expected)  # bit-exact, NaN rows included
    assert path.read_text().splitlines()[203] == "1.0,1.0,1.0,1.0"  # the 0,0,1,1 row


def test_otb_write_is_one_based_text(tmp_path: Path) -> None:
    path = tmp_path / "gt.txt"
    write_otb_boxes(path, np.array([[0.0, 9.5, 10.0, 20.0], [np.nan, 0, 0, 0]]))
    assert path.read_text() == "1.0,10.5,10.0,20.0\nnan,nan,nan,nan\n"
    with pytest.raises(ValueError, match="infinite"):
        write_otb_boxes(path, np.array([[np.inf, 0, 1, 1]]))


def test_read_boxes_zero_based(tmp_path: Path) -> None:
    path = _text(tmp_path / "gt.txt", "0.1 0.2 3 4")
    np.testing.assert_array_equal(read_boxes(path, one_based=False), [[0.1, 0.2, 3, 4]])
    np.testing.assert_array_equal(read_otb_boxes(path), [[0.1 - 1, 0.2 - 1, 3, 4]])


# --------------------------------------------------------------------------- sequences and videos


def _noise_frames(n: int, h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    """Smooth, distinct, slowly changing frames (codecs do badly on white noise)."""
    rng = np.random.default_rng(seed)
    keys = rng.uniform(0, 255, (n // 8 + 2, 4, 4, 3))
    t = np.arange(n) / 8
    k = t.astype(int)
    mix = (t - k)[:, None, None, None]
    small = (keys[k] * (1 - mix) + keys[k + 1] * mix).astype(np.float32)
    return (
        np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_CUBIC) for f in small])
        .clip(0, 255)
        .astype(np.uint8)
    )


def test_array_backed_sequence(tmp_path: Path) -> None:
    frames = _noise_frames(5)
    seq = Sequence.from_frames("mem", frames, np.zeros((4, 4)))
    assert len(seq) == 4 and len(seq.source) == 5
    assert isinstance(seq.source, ArrayFrames)
    first = seq.frame(0)
    first[:] = 0  # caller owns the returned frame
    np.testing.assert_array_equal(seq.frame(0), frames[0])
    assert [i for i, _ in seq.iter_frames(2)] == [2, 3]
    with pytest.raises(ValueError):
        seq.groundtruth[0, 0] = 1  # read-only
    with pytest.raises(ValueError, match="ground-truth rows"):
        Sequence.from_frames("mem", frames, np.zeros((6, 4)))
    with pytest.raises(IndexError):
        seq.frame(-1)


@pytest.mark.parametrize(
    ("pix_fmt", "crf", "tolerance"), [(None, 15, 5.0), ("yuv444p", 15, 3.0), ("yuv444p", 0, 1.0)]
)
def test_video_round_trip_and_exact_random_access(
    tmp_path: Path, pix_fmt: str | None, crf: int, tolerance: float
) -> None:
    frames = _noise_frames(40, 48, 64)
    path = tmp_path / "clip.mp4"
    write_video(frames, path, fps=25, keyframe_interval=8, pix_fmt=pix_fmt, crf=crf)
    seq = _only(path)
    assert seq.name == "clip" and len(seq) == 40 and not seq.has_groundtruth
    assert (seq.width, seq.height) == (64, 48)
    assert isinstance(seq.source, VideoFrames) and seq.source.fps == pytest.approx(25)
    decoded = np.stack([f for _, f in seq.iter_frames()])
    assert decoded.shape == frames.shape
    # 4:2:0 chroma (the default, for players) is most of the error on saturated frames;
    # lossless 4:4:4 leaves only RGB <-> YUV rounding.
    assert np.abs(decoded.astype(int) - frames).mean() < tolerance
    # Random access (seeks, cursor reuse, backward jumps) gives the very frames of a full pass.
    for i in [17, 18, 19, 25, 3, 0, 39, 39, 8, 7, 16, 30]:
        np.testing.assert_array_equal(seq.frame(i), decoded[i], err_msg=f"frame {i}")
    tail = list(seq.iter_frames(21))
    assert [i for i, _ in tail] == list(range(21, 40))
    np.testing.assert_array_equal(tail[0][1], decoded[21])
    assert list(seq.iter_frames(40)) == []


def test_video_groundtruth_padded_or_cut(tmp_path: Path) -> None:
    path = tmp_path / "clip.mp4"
    write_video(_noise_frames(6), path)
    padded = load_video(path, groundtruth=np.ones((2, 4)))
    assert len(padded) == 6 and np.isnan(padded.groundtruth[2:]).all()
    assert len(load_video(path, groundtruth=np.ones((9, 4)), name="x")) == 6


def test_mpeg4_video_reads_back(tmp_path: Path) -> None:
    frames = _noise_frames(10, 48, 64)
    path = tmp_path / "clip.avi"
    assert write_video(frames, path, codec="mpeg4") == "mpeg4"
    seq = _only(path)
    assert len(seq) == 10
    decoded = np.stack([f for _, f in seq.iter_frames()])
    assert np.abs(decoded.astype(int) - frames).mean() < 6.0
    for i in [7, 2, 9, 0]:
        np.testing.assert_array_equal(seq.frame(i), decoded[i])


@pytest.mark.parametrize("broken", ["missing", "shifted"])
def test_video_with_untrusted_timestamps_decodes_from_start(tmp_path: Path, broken: str) -> None:
    """White-box: with timestamps missing (no seeking) or not matching what a seek decodes
    (the seek is abandoned), random access counts frames from the start and stays exact."""
    path = tmp_path / "clip.mp4"
    write_video(_noise_frames(20, 48, 64), path, keyframe_interval=4)
    source = VideoFrames(path)
    decoded = np.stack([f for _, f in source.iter_from(0)])
    index = source._index
    if broken == "missing":
        pts: tuple[int | None, ...] = (None,) * len(index.pts)
    else:
        pts = tuple(p + 1 for p in index.pts if p is not None)
    source._index = dataclasses.replace(index, pts=pts)
    assert source._index.seekable == (broken == "shifted")
    for i in [13, 5, 19]:
        np.testing.assert_array_equal(source.read(i), decoded[i])
    np.testing.assert_array_equal(next(iter(source.iter_from(11)))[1], decoded[11])


@pytest.mark.parametrize("degrees", [90, -90, 180])
def test_video_rotation_is_applied(tmp_path: Path, degrees: int) -> None:
    frames = _noise_frames(3, 48, 64)
    path = tmp_path / "rot.mp4"
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=30)
        if not hasattr(stream, "set_display_rotation"):
            pytest.skip("this PyAV cannot write a display matrix")
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        stream.options = {"crf": "10"}
        stream.set_display_rotation(degrees)
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode(None))
    seq = _only(path)
    expected = np.rot90(frames[1], k=degrees // 90)
    got = seq.frame(1)
    assert got.shape == expected.shape
    assert np.abs(got.astype(int) - expected).mean() < 4.0


# --------------------------------------------------------------------------- real data

needs_data = pytest.mark.skipif(
    not DATA.is_dir(), reason=f"real sequences not found at {DATA.resolve()}"
)

# fmt: off
EXPECTED_LENGTHS = {
    "Biker": 142, "Bird2": 99, "Diving": 215, "Dog1": 1350, "Football1": 74, "Human3": 199,
    "Jogging.1": 307, "Jogging.2": 307, "Logo_ce": 610, "Skiing": 81, "Surfer": 376, "Toy": 271,
    "boat1": 301, "building4": 263, "person11": 241, "wakeboard10": 157, "wakeboard7": 67,
    "yamaha": 1000, "Bird1": 408, "Bolt2": 293, "Car1": 1020, "Couple": 140, "Crossing": 120,
    "DragonBaby": 113, "FaceOcc1": 892, "Freeman1": 326, "Human7": 250, "Jumping": 313,
    "Walking2": 500,
}
# fmt: on


@pytest.fixture(scope="module")
def real() -> dict[str, Sequence]:
    if not DATA.is_dir():
        pytest.skip(f"real sequences not found at {DATA.resolve()}")
    sequences = find_sequences(DATA / "train") + find_sequences(DATA / "eval")
    return {s.name: s for s in sequences}


@pytest.mark.data
@needs_data
def test_real_sequences_all_load(real: dict[str, Sequence]) -> None:
    # 28 folders (17 train + 11 eval); Jogging holds two targets.
    assert {name: len(seq) for name, seq in real.items()} == EXPECTED_LENGTHS
    for seq in real.values():
        assert seq.groundtruth.shape == (len(seq), 4)
        last = seq.frame(len(seq) - 1)
        assert last.shape == (seq.height, seq.width, 3) and last.dtype == np.uint8


@pytest.mark.data
@needs_data
def test_real_quirks(real: dict[str, Sequence]) -> None:
    assert len(real["Diving"].source) == 231 and len(real["Football1"].source) == 81
    assert not np.array_equal(real["Jogging.1"].groundtruth, real["Jogging.2"].groundtruth)
    assert np.isnan(real["yamaha"].groundtruth).all(axis=1).sum() == 213
    assert real["yamaha"].has_groundtruth
    assert (real["Biker"].groundtruth[:, 1] < 0).any()
    np.testing.assert_array_equal(real["Biker"].groundtruth[0], [261, 93, 16, 26])  # 1-based
    np.testing.assert_array_equal(real["yamaha"].groundtruth[0], [281.52, 164.56, 79.10, 153.03])
    assert detect_layout(DATA / "train" / "yamaha") is Layout.VOT
    assert detect_layout(DATA / "train" / "Logo_ce") is Layout.TC128
    np.testing.assert_array_equal(real["Logo_ce"].groundtruth[0], [420.5, 117.0, 89.5, 55.5])


@pytest.mark.data
@needs_data
@pytest.mark.parametrize("name", ["Car1", "Dog1", "Freeman1", "Jumping", "Toy"])
def test_real_grayscale_gives_three_channels(real: dict[str, Sequence], name: str) -> None:
    frame = real[name].frame(0)
    assert frame.ndim == 3 and frame.shape[2] == 3
    assert (frame[..., 0] == frame[..., 1]).all() and (frame[..., 1] == frame[..., 2]).all()


@pytest.mark.data
@pytest.mark.slow
@needs_data
def test_real_every_frame_decodes(real: dict[str, Sequence]) -> None:
    for seq in real.values():
        count = 0
        for _, frame in seq.iter_frames():
            assert frame.shape == (seq.height, seq.width, 3)
            count += 1
        assert count == len(seq)
