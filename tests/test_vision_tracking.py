"""The tracking filter (services/vision/tracking.py) on synthetic moving poses: lag, latency, coasting, loss, gate."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest

from services.common.messages import decode, encode
from services.interfaces.toolhead import Detection, Track, TrackState
from services.vision.config import TrackingParams, load_config
from services.vision.tracking import PoseTracker, TrackFeed, rot_exp, rot_log

from .conftest import ROOT

P = load_config(str(ROOT / "configs/vision.toml")).vision.tracking
FRAME_NS = 33_333_333  # 30 Hz
T0_NS = 1_000_000_000
CENTRE = np.array([120.0, -40.0, 210.0])


def _det(p_mm: np.ndarray, R: np.ndarray | None = None, oid: str = "patient", err_px: float = 0.2) -> Detection:
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if R is None else R
    T[:3, 3] = p_mm
    return Detection(object_id=oid, marker_id=1, pose_base=[float(v) for v in T.reshape(-1)],
                     pose_camera=[float(v) for v in np.eye(4).reshape(-1)], reprojection_error_px=err_px,
                     range_mm=150.0)


def _x(mm: float) -> np.ndarray:
    return np.array([mm, 0.0, 0.0])


def _pos(t: Track) -> np.ndarray:
    return np.asarray(t.pose_base).reshape(4, 4)[:3, 3]


def _sway(seed: int, amp_mm: float = 5.0, hz: float = 0.3) -> Callable[[float], np.ndarray]:
    """The head's motion the issue names: 5 mm on every axis at 0.3 Hz, each axis its own phase."""
    ph = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, 3)
    return lambda t: CENTRE + amp_mm * np.sin(2.0 * math.pi * hz * t + ph)


def _run(truth: Callable[[float], np.ndarray], latency_s: float, noise_mm: float, seed: int, seconds: float = 20.0,
         p: TrackingParams = P) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Errors at the publish time (3-D, mm) of: the track, the raw detection, the filter's estimate at exposure."""
    tr, rng = PoseTracker(p), np.random.default_rng(seed)
    track, raw, uncomp = [], [], []
    for k in range(int(seconds * 30)):
        t = k * FRAME_NS * 1e-9
        z = truth(t) + rng.normal(0.0, noise_mm, 3)
        frame = T0_NS + k * FRAME_NS
        tr.step(frame, [_det(z)])
        (out,) = tr.tracks(frame + int(latency_s * 1e9), frame)
        (at_exposure,) = tr.tracks(frame, frame)
        if k >= 30:  # the first second: the filter's velocity converging from rest
            goal = truth(t + latency_s)
            track.append(np.linalg.norm(_pos(out) - goal))
            raw.append(np.linalg.norm(z - goal))
            uncomp.append(np.linalg.norm(_pos(at_exposure) - goal))
        assert out.state is TrackState.TRACKING
    assert tr.gated == 0 and tr.restarts == 0  # real motion never trips the gate
    return np.array(track), np.array(raw), np.array(uncomp)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_follows_5mm_at_0_3hz_without_lag(seed: int) -> None:
    """5 mm at 0.3 Hz on every axis, 0.3 mm detection noise, 60 ms exposure-to-publish: the track is within
    0.7 mm mean / 1.2 mm p95 (3-D) of where the object is at the publish time, closer than the detections."""
    track, raw, _ = _run(_sway(seed), 0.06, 0.3, seed)
    assert track.mean() <= 0.7 and np.percentile(track, 95) <= 1.2, (track.mean(), np.percentile(track, 95))
    assert track.mean() < 0.8 * raw.mean(), (track.mean(), raw.mean())


def test_latency_is_compensated() -> None:
    """Noise-free, 100 ms from exposure to publish: the estimate at exposure is 0.94 mm per axis behind at
    the sway's peak speed; predicted to the publish time it is within 0.45 mm (the constant-velocity filter's
    own lag behind the sway's acceleration, 0.3-0.36 mm)."""
    track, _, uncomp = _run(_sway(7), 0.10, 0.0, 7)
    assert uncomp.max() > 1.2, uncomp.max()
    assert track.max() <= 0.45 and track.max() < uncomp.max() / 3.0, (track.max(), track.mean())
    tr = PoseTracker(P)
    tr.step(T0_NS, [_det(CENTRE)])
    (t,) = tr.tracks(T0_NS + 100_000_000, T0_NS)
    assert (t.stamp_ns, t.measured_stamp_ns, t.frame_stamp_ns) == (T0_NS + 100_000_000, T0_NS, T0_NS)
    assert t.age_s == pytest.approx(0.1)


def _moving_then_gone(tr: PoseTracker, v_mm_s: np.ndarray, frames: int) -> int:
    """`frames` frames of an object moving at v; returns the last frame's stamp."""
    for k in range(frames):
        tr.step(T0_NS + k * FRAME_NS, [_det(CENTRE + v_mm_s * k * FRAME_NS * 1e-9)])
    return T0_NS + (frames - 1) * FRAME_NS


def test_coasting_after_one_missed_frame_then_lost_on_time() -> None:
    tr, v = PoseTracker(P), np.array([10.0, 0.0, 0.0])
    last = _moving_then_gone(tr, v, 60)
    states: list[tuple[float, Track]] = []
    for k in range(1, 40):
        frame = last + k * FRAME_NS
        tr.step(frame, [] if k % 2 else None)  # nothing seen, or the frame's detections withheld (no tip pose)
        (t,) = tr.tracks(frame, frame)
        states.append(((frame - last) * 1e-9, t))
    assert states[0][1].state is TrackState.COASTING  # at once, after one missed frame
    coasting = [a for a, t in states if t.state is TrackState.COASTING]
    lost = [a for a, t in states if t.state is TrackState.LOST]
    assert coasting and lost and max(coasting) < P.lost_after_s <= min(lost) < P.lost_after_s + FRAME_NS * 1e-9
    assert all(a < b for a, b in zip(coasting, lost, strict=False))  # never back from lost on its own
    # Coasting extrapolates along the velocity for at most max_predict_s, then holds; the std keeps growing.
    by_age = {round(a, 3): t for a, t in states}
    p_last = CENTRE + v * (last - T0_NS) * 1e-9
    early = next(t for a, t in states if a >= 0.1)
    assert _pos(early)[0] == pytest.approx(p_last[0] + 10.0 * (early.age_s), abs=0.3)
    held = [t for a, t in states if P.max_predict_s < a < P.lost_after_s]
    assert held and all(np.allclose(_pos(t), _pos(held[0])) for t in held)
    assert _pos(held[0])[0] == pytest.approx(p_last[0] + 10.0 * P.max_predict_s, abs=0.3)
    stds = [t.position_std_mm for a, t in sorted(by_age.items()) if t.state is TrackState.COASTING]
    assert all(b > a for a, b in itertools.pairwise(stds))
    gone = states[-1][1]
    assert gone.state is TrackState.LOST and gone.velocity_mm_s == [0.0, 0.0, 0.0]
    # Seen again after the loss: a new track, measured from this frame on.
    again = last + 40 * FRAME_NS
    tr.step(again, [_det(CENTRE + np.array([30.0, 0.0, 0.0]))])
    (t,) = tr.tracks(again, again)
    assert t.state is TrackState.TRACKING and t.tracked_s == 0.0 and t.measured_stamp_ns == again
    assert _pos(t) == pytest.approx(CENTRE + np.array([30.0, 0.0, 0.0]))


def test_outlier_gate() -> None:
    tr = PoseTracker(P)
    last = _moving_then_gone(tr, np.zeros(3), 30)
    (before,) = tr.tracks(last, last)
    # One wild position (a mis-decoded marker) and one flipped orientation (ArUco's ambiguity): both rejected,
    # the track coasts through them without moving.
    for k, det in ((1, _det(CENTRE + _x(25.0))), (2, _det(CENTRE, rot_exp(np.radians([0.0, 60.0, 0.0]))))):
        tr.step(last + k * FRAME_NS, [det])
        (t,) = tr.tracks(last + k * FRAME_NS, last + k * FRAME_NS)
        assert t.state is TrackState.COASTING and np.linalg.norm(_pos(t) - _pos(before)) < 0.1
        assert np.degrees(np.linalg.norm(rot_log(np.asarray(t.pose_base).reshape(4, 4)[:3, :3]))) < 0.1
    assert tr.gated == 2
    # Good ones again: tracking at once, still one track (no restart).
    tr.step(last + 3 * FRAME_NS, [_det(CENTRE)])
    assert tr.tracks(last + 3 * FRAME_NS, last + 3 * FRAME_NS)[0].state is TrackState.TRACKING
    # A jerk of 3.5 mm from one frame to the next (under gate_min_mm) is motion, never an outlier.
    tr.step(last + 4 * FRAME_NS, [_det(CENTRE + _x(3.5))])
    assert tr.gated == 2 and tr.tracks(last + 4 * FRAME_NS, last + 4 * FRAME_NS)[0].state is TrackState.TRACKING
    # The object really moved 15 mm (a bump of the station): reacquire_frames consistent rejections, then the
    # track restarts there.
    jumped = CENTRE + _x(18.5)
    for k in range(5, 5 + P.reacquire_frames):
        tr.step(last + k * FRAME_NS, [_det(jumped + np.random.default_rng(k).normal(0.0, 0.3, 3))])
    assert tr.restarts == 1
    (t,) = tr.tracks(last + (4 + P.reacquire_frames) * FRAME_NS, last + (4 + P.reacquire_frames) * FRAME_NS)
    assert t.state is TrackState.TRACKING and np.linalg.norm(_pos(t) - jumped) < 1.5 and t.tracked_s == 0.0


def test_rejections_that_disagree_never_restart() -> None:
    tr = PoseTracker(P)
    last = _moving_then_gone(tr, np.zeros(3), 30)
    for k in range(1, 10):
        tr.step(last + k * FRAME_NS, [_det(CENTRE + _x(20.0 * (-1) ** k))])
    assert tr.restarts == 0 and tr.gated == 9
    (t,) = tr.tracks(last + 9 * FRAME_NS, last + 9 * FRAME_NS)
    assert t.state is TrackState.COASTING and np.linalg.norm(_pos(t) - CENTRE) < 0.1


def test_objects_tracked_separately_best_marker_kept() -> None:
    tr = PoseTracker(P)
    tr.step(T0_NS, [_det(CENTRE, oid="patient", err_px=2.0), _det(CENTRE + 1.0, oid="patient", err_px=0.1),
                    _det(CENTRE + 50.0, oid="tube_rack")])
    out = tr.tracks(T0_NS, T0_NS, seq_start=7)
    assert [t.object_id for t in out] == ["patient", "tube_rack"] and [t.seq for t in out] == [7, 8]
    assert _pos(out[0]) == pytest.approx(CENTRE + 1.0)  # the better-measured marker of the two
    tr.step(T0_NS + FRAME_NS, [_det(CENTRE + 1.0, oid="patient")])
    states = {t.object_id: t.state for t in tr.tracks(T0_NS + FRAME_NS, T0_NS + FRAME_NS)}
    assert states == {"patient": TrackState.TRACKING, "tube_rack": TrackState.COASTING}


def test_orientation_low_pass() -> None:
    """A 10 degree turn held: the orientation follows with the configured time constant, without overshoot."""
    tr = PoseTracker(P)
    tr.step(T0_NS, [_det(CENTRE)])
    turned = rot_exp(np.radians([0.0, 0.0, 10.0]))
    angles = []
    for k in range(1, 31):
        tr.step(T0_NS + k * FRAME_NS, [_det(CENTRE, turned)])
        (t,) = tr.tracks(T0_NS + k * FRAME_NS, T0_NS + k * FRAME_NS)
        angles.append(math.degrees(float(np.linalg.norm(rot_log(np.asarray(t.pose_base).reshape(4, 4)[:3, :3])))))
    tau_frames = P.orientation_tau_s / (FRAME_NS * 1e-9)
    k_tau = round(tau_frames) - 1
    assert angles[k_tau] == pytest.approx(10.0 * (1.0 - math.exp(-1.0)), abs=0.5)
    assert all(b >= a for a, b in itertools.pairwise(angles)) and angles[-1] <= 10.0 + 1e-9
    assert angles[-1] > 9.9


def test_tracks_stay_encodable_whatever_the_input() -> None:
    """A diverged or absurd input gives a clipped track the message type accepts, never an encoding failure."""
    p = TrackingParams(enabled=True, gate_min_mm=1000.0, gate_sigma=100.0)
    tr = PoseTracker(p)
    tr.step(T0_NS, [_det(np.array([9_000.0, 0.0, 0.0]))])
    tr.step(T0_NS + FRAME_NS, [_det(np.array([-9_000.0, 0.0, 0.0]))])
    sent: list[bytes] = []

    class Pub:
        def put(self, data: bytes) -> None:
            sent.append(data)

    feed = TrackFeed(p, Pub(), lambda: T0_NS + 10 * 3_600 * 1_000_000_000)
    feed.tracker = tr
    feed.frame(T0_NS + 2 * FRAME_NS, [])
    (t,) = [decode(b, Track) for b in sent]
    assert t.state is TrackState.LOST and max(abs(v) for v in t.pose_base) <= 10_000.0
    assert t.age_s <= 3_600.0 and t.position_std_mm <= 10_000.0
    assert decode(encode(t), Track) == t


def test_tracking_is_on_in_the_config_and_off_in_the_schema() -> None:
    # configs/vision.toml turns it on (issue 15: the force loop consumes it; made only while subscribed); a
    # config without the table has none.
    assert P.enabled is True and TrackingParams().enabled is False
