"""C3D and TRC written a chunk of frames at a time: the one-call files' bytes; never half-written."""

import struct

import numpy as np
import pytest

from mocap.motion_files import ExportError, read_c3d, read_trc, write_c3d, write_trc
from mocap.motion_writers import C3DWriter, TRCWriter
from mocap.trajectories import Trajectories


def take(n_frames, n_markers, first=3, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n_frames, n_markers, 3))
    pos[rng.random((n_frames, n_markers)) < 0.1] = np.nan
    filled = (rng.random((n_frames, n_markers)) < 0.1) & np.isfinite(pos[..., 0])
    return Trajectories(tuple(f"m{i}" for i in range(n_markers)), pos, 100.0,
                        frames=np.arange(first, first + n_frames), filled=filled)


@pytest.mark.parametrize("chunk", [1, 7, 64])
def test_c3d_in_chunks_is_the_one_call_file(tmp_path, chunk):
    tr = take(150, 5)
    write_c3d(tmp_path / "one.c3d", tr)
    with C3DWriter(tmp_path / "chunks.c3d", tr.labels, int(tr.frames[0]), tr.n_frames, 100.0) as w:
        for lo in range(0, tr.n_frames, chunk):
            w.write(tr.positions[lo:lo + chunk], tr.filled[lo:lo + chunk])
    assert (tmp_path / "chunks.c3d").read_bytes() == (tmp_path / "one.c3d").read_bytes()
    back = read_c3d(tmp_path / "chunks.c3d")
    np.testing.assert_allclose(back.positions, tr.positions, atol=1e-6)
    np.testing.assert_array_equal(back.frames, tr.frames)


def test_c3d_header_counts_follow_the_frames_announced(tmp_path):
    """Header last frame and POINT:FRAMES are the announced count; the data ends on a 512-byte block."""
    tr = take(1000, 3, first=0)
    with C3DWriter(tmp_path / "a.c3d", tr.labels, 0, 1000, 100.0) as w:
        for lo in range(0, 1000, 300):
            w.write(tr.positions[lo:lo + 300])
    raw = (tmp_path / "a.c3d").read_bytes()
    first, last = struct.unpack_from("<HH", raw, 6)
    data_block = struct.unpack_from("<H", raw, 16)[0]
    assert (first, last) == (1, 1000)
    assert len(raw) == (data_block - 1) * 512 + -(-1000 * 3 * 16 // 512) * 512
    assert read_c3d(tmp_path / "a.c3d").n_frames == 1000


@pytest.mark.parametrize("chunk", [1, 10])
def test_trc_in_chunks_is_the_one_call_file(tmp_path, chunk):
    tr = take(40, 4)
    (tmp_path / "one").mkdir()
    write_trc(tmp_path / "one" / "take.trc", tr, axes="y-up", decimals=3)
    with TRCWriter(tmp_path / "take.trc", tr.labels, int(tr.frames[0]), tr.n_frames, 100.0,
                   axes="y-up", decimals=3) as w:
        for lo in range(0, tr.n_frames, chunk):
            w.write(tr.positions[lo:lo + chunk])
    assert (tmp_path / "take.trc").read_text() == (tmp_path / "one" / "take.trc").read_text()
    assert read_trc(tmp_path / "take.trc").n_frames == 40


@pytest.mark.parametrize("cls", [C3DWriter, TRCWriter])
def test_too_few_or_too_many_frames_write_nothing(tmp_path, cls):
    tr = take(20, 2)
    w = cls(tmp_path / "short.out", tr.labels, 0, 20, 100.0)
    w.write(tr.positions[:10])
    with pytest.raises(ExportError, match="10 frames written of the 20 announced"):
        w.close()
    w = cls(tmp_path / "long.out", tr.labels, 0, 5, 100.0)
    with pytest.raises(ExportError, match="more than the 5 announced"):
        w.write(tr.positions[:10])
    w.discard()
    with pytest.raises(ExportError, match=r"\(n, 2, 3\)"):
        with cls(tmp_path / "shape.out", tr.labels, 0, 5, 100.0) as w:
            w.write(tr.positions[:5, :1])
    assert list(tmp_path.iterdir()) == []


def test_c3d_writer_refuses_no_frame_and_bad_labels(tmp_path):
    with pytest.raises(ExportError, match="nothing to write to C3D"):
        C3DWriter(tmp_path / "a.c3d", ("a",), 0, 0, 100.0)
    with pytest.raises(ExportError, match="labels repeat"):
        C3DWriter(tmp_path / "a.c3d", ("a", "a"), 0, 3, 100.0)
    assert list(tmp_path.iterdir()) == []
