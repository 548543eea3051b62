"""Continuous tracking: a filtered, latency-compensated base-frame pose per object from the detections."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from services.common.messages import encode
from services.interfaces.toolhead import Detection, Track, TrackState

from .config import TrackingParams

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
# Every number a Track carries stays inside its message bounds (services/interfaces/toolhead.py): a filter
# fed nonsense publishes a clipped, honest-looking-bad track (huge std), never an unencodable one.
POS_LIMIT_MM = 9_999.0
VEL_LIMIT_MM_S = 9_999.0
STD_LIMIT_MM = 9_999.0
AGE_LIMIT_S = 3_600.0


def rot_log(R: F64) -> F64:
    """The rotation vector (axis * angle, rad) of a rotation matrix; stable near 0 and pi."""
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) * 0.5))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    if math.pi - angle < 1e-4:
        # Near a half turn the antisymmetric part vanishes: the axis is the column of R + I largest in norm.
        B = R + np.eye(3)
        axis = B[:, int(np.argmax(np.linalg.norm(B, axis=0)))]
        return angle * axis / np.linalg.norm(axis)
    return angle / (2.0 * math.sin(angle)) * w


def rot_exp(v: F64) -> F64:
    """The rotation matrix of a rotation vector (Rodrigues)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def orthonormal(R: F64) -> F64:
    """The nearest rotation to a 3x3 matrix (a detection's rotation is one up to rounding)."""
    u, _, vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(u @ vt))
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt)


class ConstantVelocity:
    """A constant-velocity Kalman filter on a 3-D position, one independent (position, velocity) pair per axis.

    The process noise is white acceleration of spectral density `accel_psd` (mm^2/s^3, the continuous model),
    the measurement noise isotropic `meas_std_mm`: the three axes decouple exactly, so the state is 3x2.
    """

    def __init__(self, p0_mm: F64, meas_std_mm: float, accel_psd: float, init_vel_std_mm_s: float) -> None:
        self.x = np.stack([np.asarray(p0_mm, float), np.zeros(3)], axis=1)  # (3, 2): position, velocity
        r = meas_std_mm ** 2
        self.P = np.array([[r, 0.0], [0.0, init_vel_std_mm_s ** 2]])  # the same 2x2 for every axis
        self.r, self.q = r, accel_psd

    def predicted(self, dt: float) -> tuple[F64, F64]:
        """The state and covariance dt seconds on, without changing the filter."""
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt ** 3 / 3.0, dt ** 2 / 2.0], [dt ** 2 / 2.0, dt]])
        return self.x @ F.T, F @ self.P @ F.T + Q

    def innovation(self, z_mm: F64, dt: float) -> tuple[F64, float, float]:
        """The measurement's residual against the prediction dt on, its variance per axis, and the prediction's P."""
        x, P = self.predicted(dt)
        return np.asarray(z_mm) - x[:, 0], float(P[0, 0] + self.r), float(P[0, 0])

    def update(self, z_mm: F64, dt: float) -> None:
        x, P = self.predicted(dt)
        s = P[0, 0] + self.r
        K = P[:, 0] / s  # (2,): the same gain on every axis
        self.x = x + np.outer(np.asarray(z_mm) - x[:, 0], K)
        self.P = P - np.outer(K, P[0, :])


@dataclass
class ObjectTrack:
    """One object's filter state: position filter, low-passed orientation, timing of its measurements."""

    object_id: str
    kf: ConstantVelocity
    R: F64  # the low-passed orientation in the base frame
    updated_ns: int  # exposure stamp of the last accepted measurement
    first_ns: int  # exposure stamp of the measurement that started this track
    rejected: int = 0  # consecutive gated measurements
    missed: int = 0  # consecutive frames without an accepted measurement
    lost: bool = False
    pending: list[F64] = field(default_factory=list)  # the consecutive rejected positions (re-acquisition)


class PoseTracker:
    """Per-object tracks from each frame's detections; `tracks(now_ns)` predicts them to the publish time.

    Per frame (`step`): each object seen is gated against its track's prediction at the frame's exposure
    stamp (`gate_sigma` on the position innovation, with `gate_min_mm` as a floor so that real motion under
    it always passes, and `gate_rotation_deg` on the orientation, where an ArUco pose flip shows); an accepted
    measurement updates the filter; `reacquire_frames` consecutive rejected ones that agree with each other
    (within `gate_min_mm`) restart the track there (the object really moved). A frame without an accepted
    measurement makes the track `coasting`; `lost_after_s` after the last accepted exposure it is `lost`, and
    the next detection starts a new track. Objects never seen have no track.
    """

    def __init__(self, p: TrackingParams) -> None:
        self.p = p
        self._tracks: dict[str, ObjectTrack] = {}
        self.accepted = self.gated = self.restarts = 0  # counts, for the log and the tests

    def reset(self) -> None:
        self._tracks.clear()

    def step(self, frame_ns: int, detections: list[Detection] | None) -> None:
        """One processed frame (None: its detections were withheld, e.g. no tip pose: every track misses it)."""
        best: dict[str, Detection] = {}
        for d in detections or []:
            b = best.get(d.object_id)
            if b is None or d.reprojection_error_px < b.reprojection_error_px:
                best[d.object_id] = d  # an object with several markers in view: its best-measured one
        for oid, d in best.items():
            T = np.asarray(d.pose_base, float).reshape(4, 4)
            if not np.all(np.isfinite(T)):
                continue
            self._measure(oid, frame_ns, T[:3, 3].copy(), orthonormal(T[:3, :3]))
        for oid, tr in self._tracks.items():
            if oid not in best:
                tr.missed += 1
            if not tr.lost and (frame_ns - tr.updated_ns) * 1e-9 >= self.p.lost_after_s:
                tr.lost = True
                log.info("track %s lost (%.2f s without a measurement)", oid, (frame_ns - tr.updated_ns) * 1e-9)

    def _start(self, oid: str, frame_ns: int, z: F64, R: F64) -> None:
        kf = ConstantVelocity(z, self.p.position_std_mm, self.p.accel_psd_mm2_s3, self.p.initial_velocity_std_mm_s)
        self._tracks[oid] = ObjectTrack(oid, kf, R, frame_ns, frame_ns)

    def _measure(self, oid: str, frame_ns: int, z: F64, R: F64) -> None:
        tr = self._tracks.get(oid)
        if tr is None or tr.lost:
            self._start(oid, frame_ns, z, R)
            self.accepted += 1
            return
        dt = (frame_ns - tr.updated_ns) * 1e-9
        if dt <= 0.0:
            return  # the same exposure again (a still scene re-read) or one out of order: nothing new
        nu, s, _ = tr.kf.innovation(z, dt)
        dist = float(np.linalg.norm(nu))
        turn = math.degrees(float(np.linalg.norm(rot_log(tr.R.T @ R))))
        if (dist > self.p.gate_min_mm and dist * dist / s > self.p.gate_sigma ** 2 * 3.0) \
                or turn > self.p.gate_rotation_deg:
            self.gated += 1
            tr.missed += 1
            tr.rejected += 1
            if tr.pending and np.linalg.norm(z - tr.pending[-1]) > self.p.gate_min_mm:
                tr.pending.clear()  # rejected measurements that disagree with each other: noise, not a move
            tr.pending.append(z)
            if len(tr.pending) >= self.p.reacquire_frames:
                log.info("track %s restarted: %d consistent measurements %.1f mm / %.0f deg off the track",
                         oid, len(tr.pending), dist, turn)
                self._start(oid, frame_ns, z, R)
                self.restarts += 1
            return
        tr.kf.update(z, dt)
        # Orientation: a first-order low-pass on the rotation group, time constant orientation_tau_s.
        a = 1.0 - math.exp(-dt / self.p.orientation_tau_s)
        tr.R = orthonormal(tr.R @ rot_exp(a * rot_log(tr.R.T @ R)))
        tr.updated_ns, tr.missed, tr.rejected = frame_ns, 0, 0
        tr.pending.clear()
        self.accepted += 1

    def tracks(self, now_ns: int, frame_ns: int, seq_start: int = 0) -> list[Track]:
        """Every track as of `now_ns` (the publish time), each predicted from its last exposure to then.

        The pose is extrapolated at most `max_predict_s` past the last accepted exposure (a long coast
        holds the pose there, its std keeps growing); a lost track carries its last filtered pose, zero velocity.
        """
        out: list[Track] = []
        for i, (oid, tr) in enumerate(sorted(self._tracks.items())):
            age = max(0.0, (now_ns - tr.updated_ns) * 1e-9)
            x, P = tr.kf.predicted(min(age, self.p.max_predict_s))
            if age > self.p.max_predict_s:
                _, P = tr.kf.predicted(age)
            if tr.lost or age >= self.p.lost_after_s:  # a publish late enough is lost whatever the frames said
                state, x = TrackState.LOST, tr.kf.x.copy()
                x[:, 1] = 0.0
            elif tr.missed:
                state = TrackState.COASTING
            else:
                state = TrackState.TRACKING
            T = np.eye(4)
            T[:3, :3] = tr.R
            T[:3, 3] = np.clip(x[:, 0], -POS_LIMIT_MM, POS_LIMIT_MM)
            std = min(math.sqrt(max(float(P[0, 0]), 0.0)), STD_LIMIT_MM)
            out.append(Track(
                stamp_ns=now_ns, seq=seq_start + i, object_id=oid, frame_stamp_ns=frame_ns,
                measured_stamp_ns=tr.updated_ns, state=state, pose_base=[float(v) for v in T.reshape(-1)],
                velocity_mm_s=[float(v) for v in np.clip(x[:, 1], -VEL_LIMIT_MM_S, VEL_LIMIT_MM_S)],
                position_std_mm=std, age_s=min(age, AGE_LIMIT_S),
                tracked_s=min(max(0.0, (tr.updated_ns - tr.first_ns) * 1e-9), AGE_LIMIT_S),
            ))
        return out


class TrackFeed:
    """`tool/track` from the camera loop: each processed frame's detections in, every track out, stamped now."""

    def __init__(self, p: TrackingParams, publisher: object, now_ns: Callable[[], int]) -> None:
        self.tracker = PoseTracker(p)
        self.publisher: Any = publisher
        self._now_ns = now_ns
        self._seq = 0
        self.published = 0

    def frame(self, frame_ns: int, detections: list[Detection] | None) -> None:
        self.tracker.step(frame_ns, detections)
        # The publish time is read after the filter ran: the prediction covers the whole pipeline's latency
        # (exposure -> read -> detection -> filter) up to the put, not just the camera's.
        tracks = self.tracker.tracks(max(self._now_ns(), frame_ns), frame_ns, self._seq)
        for t in tracks:
            self.publisher.put(encode(t))
        self._seq += len(tracks)
        self.published += len(tracks)
