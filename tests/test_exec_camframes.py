"""RGB-D frames over zenoh: exact round trip (float32 m and uint16 mm), malformed frames, collection timeout."""

import numpy as np
import pytest

from vbm.execution.camframes import CameraPublisher, FrameCollector, FrameError, decode_frame, encode_frame
from vbm.execution.testing import session_pair

K = [[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]]


def _frame(seed):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), rng.uniform(0.3, 4.0, (48, 64)).astype(np.float32)


def test_encode_decode_exact():
    rgb, depth = _frame(0)
    T = np.arange(16, dtype=float).reshape(4, 4)
    f = decode_frame(encode_frame("cam0", rgb, depth, K, T, 5))
    assert f["camera"] == "cam0" and f["stamp_ns"] == 5
    assert np.array_equal(f["rgb"], rgb) and np.array_equal(f["depth"], depth)
    assert np.array_equal(f["K"], np.array(K)) and np.array_equal(f["T_world_camera"], T)
    mm = np.array([[0, 1500]], dtype=np.uint16)
    f = decode_frame(encode_frame("c", np.zeros((1, 2, 3), np.uint8), mm, K, np.eye(4)))
    assert f["depth"].dtype == np.float32 and f["depth"].tolist() == [[0.0, 1.5]]
    for bad in (b"", b"XXXX\0\0\0\0", encode_frame("c", rgb, depth, K, np.eye(4))[:-3]):
        with pytest.raises(FrameError):
            decode_frame(bad)
    with pytest.raises(FrameError, match="rgb must be"):
        encode_frame("c", rgb[:10], depth, K, np.eye(4))


def test_frames_over_zenoh_between_two_sessions():
    with session_pair() as (s, ps, rs):
        col = FrameCollector(ps, s.keys)
        pubs = [CameraPublisher(rs, s.keys, name) for name in ("cam0", "cam1")]
        assert all(p.wait_subscribers(5.0) for p in pubs)
        sent = {}
        for i in range(3):
            for p in pubs:
                rgb, depth = _frame(i)
                sent[(p.camera, i)] = depth
                p.publish(rgb, depth, K, np.eye(4), stamp_ns=i)
        got = col.collect(["cam0", "cam1"], 3, timeout=5.0)
        for cam, frames in got.items():
            assert [f["stamp_ns"] for f in frames] == [0, 1, 2]
            assert all(np.array_equal(f["depth"], sent[(cam, f["stamp_ns"])]) for f in frames)
        rs.put(s.keys.camera("cam0"), b"garbage")
        with pytest.raises(TimeoutError, match="cam2"):
            col.collect(["cam2"], 1, timeout=0.3)
        assert col.bad == 1
        for p in pubs:
            p.close()
        col.close()
