"""Kinematic model against the paper's equations (sec. 3), plus Jacobians, cable FK and input checks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.robot_model import model as m
from services.robot_model.robot import DEFAULT_CONFIG, RobotModel, load_model, load_robot

MODEL = load_model(DEFAULT_CONFIG)
S, D1, D2, R = 50.0, 10.0, 14.0, 15.0
LIM = math.radians(85.0)

angle = st.floats(-LIM, LIM, allow_nan=False)
nonzero = st.floats(1e-3, LIM) | st.floats(-LIM, -1e-3)
alphas = st.tuples(angle, angle, angle, angle).map(np.array)
FAST = settings(max_examples=60, deadline=None)


def unit_alpha(a1: float, a2: float) -> np.ndarray:
    return np.array([a1, a2, 0.0, 0.0])


def paper_xyz(a1: float, a2: float) -> np.ndarray:
    """Eqs. (10)-(12) with R_i = S/alpha_i (eqs. 14, 15), exactly as printed."""
    R1, R2 = S / a1, S / a2
    s1, c1, s2, c2 = math.sin(a1), math.cos(a1), math.sin(a2), math.cos(a2)
    x = R1 - R1 * c1 + D1 * s1 + R2 * s1 * s2 + D2 * s1 * c2
    y = R2 - R2 * c2 + D2 * s2
    z = R1 * s1 + D1 * c1 + R2 * s2 * c1 + D2 * c1 * c2
    return np.array([x, y, z])


def test_config_matches_paper_numbers() -> None:
    assert MODEL.S[:2].tolist() == [S, S]
    assert MODEL.d[:2].tolist() == [D1, D2]
    assert np.allclose(np.degrees(MODEL.limit), 85.0)
    assert np.allclose(np.abs(MODEL.lever[[0, 1], 0]), R)


@FAST
@given(nonzero, nonzero)
def test_series_unit_tip_is_eqs_10_to_12(a1: float, a2: float) -> None:
    p = m.section_frames(MODEL, unit_alpha(a1, a2))[1][:3, 3]
    assert np.allclose(p, paper_xyz(a1, a2), rtol=0, atol=1e-9)


def test_eq_13_straight_robot() -> None:
    frames = m.section_frames(MODEL, np.zeros(4))
    assert np.allclose(frames[1][:3, 3], [0, 0, 2 * S + D1 + D2], atol=1e-12)
    assert np.allclose(frames[3][:3, 3], [0, 0, MODEL.S.sum() + MODEL.d.sum()], atol=1e-12)


@pytest.mark.parametrize("a", [1e-12, -1e-12, 1e-8, 1e-5, 1e-3])
def test_straight_limit_has_no_nan_and_matches_s_plus_d(a: float) -> None:
    alpha = np.full(4, a)
    L = m.cable_lengths(MODEL, alpha)
    straight = np.cumsum(MODEL.S + MODEL.d)[MODEL.cable_section]
    assert np.isfinite(L).all()
    assert np.allclose(L, straight, atol=100 * abs(a) * R)
    T = m.fk(MODEL, alpha)
    J, Jz = m.jacobian(MODEL, alpha, tool=True)
    assert np.isfinite(T).all() and np.isfinite(J).all() and np.isfinite(Jz).all()
    assert np.allclose(T[:3, 3], [0, 0, 248.0], atol=1e-9 + 500 * abs(a))
    res = m.cable_fk(MODEL, L)
    assert np.allclose(res.alpha, alpha, atol=1e-12)


@FAST
@given(nonzero, nonzero)
def test_cable_lengths_are_eqs_35_36_41_42(a1: float, a2: float) -> None:
    L = m.cable_lengths(MODEL, unit_alpha(a1, a2))
    R1, R2 = S / a1, S / a2
    h1, h2 = math.sin(a1 / 2), math.sin(a2 / 2)
    l0 = 2 * R1 * h1  # eq. (34)
    expect = [
        2 * (R1 - R) * h1 + D1,  # (35)
        2 * (R1 + R) * h1 + D1,  # (36)
        l0 + 2 * (R2 - R) * h2 + D1 + D2,  # (41)
        l0 + 2 * (R2 + R) * h2 + D1 + D2,  # (42)
    ]
    assert np.allclose(L[:4], expect, rtol=0, atol=1e-9)
    # Eqs. (19)-(24), (26), (29), (30): the cable variations.
    dl1, dl2 = 2 * (R1 - R) * h1 - S, 2 * (R1 + R) * h1 - S
    dl0 = 2 * S / a1 * h1 - S
    dl32, dl42 = 2 * (R2 - R) * h2 - S, 2 * (R2 + R) * h2 - S
    assert math.isclose(L[0], S + dl1 + D1, abs_tol=1e-9)
    assert math.isclose(L[1], S + dl2 + D1, abs_tol=1e-9)
    assert math.isclose(L[2], 2 * S + dl0 + dl32 + D1 + D2, abs_tol=1e-9)
    assert math.isclose(L[3], 2 * S + dl0 + dl42 + D1 + D2, abs_tol=1e-9)


def abc_xyz(L: np.ndarray, paper_c: bool) -> np.ndarray:
    """Eqs. (16)-(18): tip from cable lengths through A, B, C."""
    l1, l2, l3, l4 = L[:4]
    A = (l1 + l2 - 2 * D1) * R / (l2 - l1)
    B = S * (l2 - l1) / ((l2 + l1 - 2 * D1) * R)
    # As printed the paper subtracts 2*d1 once too often; eqs. (6)-(9) give l32+l42 = l3+l4-l1-l2.
    extra = 2 * D1 if paper_c else 0.0
    C = (l3 + l4 - l1 - l2 - extra - 2 * D2) * R / (l4 - l3)
    x = A * (1 - math.cos(B)) + D1 * math.sin(B) + C * math.sin(B) * math.sin(S / C)
    x += D2 * math.sin(B) * math.cos(S / C)
    y = C * (1 - math.cos(S / C)) + D2 * math.sin(S / C)
    z = A * math.sin(B) + D1 * math.cos(B) + C * math.sin(S / C) * math.cos(B)
    z += D2 * math.cos(B) * math.cos(S / C)
    return np.array([x, y, z])


@FAST
@given(nonzero, nonzero)
def test_tip_from_cable_lengths_eqs_16_to_18(a1: float, a2: float) -> None:
    alpha = unit_alpha(a1, a2)
    L = m.cable_lengths(MODEL, alpha)
    p = m.section_frames(MODEL, alpha)[1][:3, 3]
    assert np.allclose(abc_xyz(L, paper_c=False), p, atol=1e-6)
    assert np.allclose(m.cable_fk(MODEL, L).alpha, alpha, atol=1e-9)


def test_printed_c_of_eq_18_is_inconsistent() -> None:
    alpha = unit_alpha(0.5, 0.7)
    L = m.cable_lengths(MODEL, alpha)
    p = m.section_frames(MODEL, alpha)[1][:3, 3]
    assert np.linalg.norm(abc_xyz(L, paper_c=True) - p) > 1.0


@FAST
@given(alphas)
def test_cable_fk_inverts_cable_lengths(alpha: np.ndarray) -> None:
    res = m.cable_fk(MODEL, m.cable_lengths(MODEL, alpha))
    assert np.abs(res.alpha - alpha).max() <= 1e-9
    assert np.abs(res.residual_mm).max() <= 1e-9


@pytest.mark.parametrize(
    ("cable", "delta", "section", "words"),
    [
        (2, 3.0, "s2", "residual"),
        (0, 1.0, "s1", "residual"),
        (6, 2.0, "s4", "residual"),
        (1, 80.0, "s1", "sin(alpha/2)"),
        (4, -40.0, "s3", "beyond"),
    ],
)
def test_cable_fk_rejects_inconsistent_lengths(cable: int, delta: float, section: str, words: str) -> None:
    L = m.cable_lengths(MODEL, np.array([0.3, -0.2, 0.4, 0.1]))
    L[cable] += delta
    with pytest.raises(m.CableLengthError, match=f"no configuration produces: section {section}") as e:
        m.cable_fk(MODEL, L)
    assert words in str(e.value)


@FAST
@given(alphas)
def test_jacobians_match_finite_differences(alpha: np.ndarray) -> None:
    alpha = np.clip(alpha, -LIM + 1e-5, LIM - 1e-5)
    for tool, swab in [(False, False), (True, False), (True, True)]:
        Jp, Jz = m.jacobian(MODEL, alpha, tool=tool, swab_held=swab)
        h = 1e-6
        for i in range(4):
            e = np.zeros(4)
            e[i] = h
            if tool:
                P, Q = m.tool_pose(MODEL, alpha + e, swab), m.tool_pose(MODEL, alpha - e, swab)
            else:
                P, Q = m.fk(MODEL, alpha + e), m.fk(MODEL, alpha - e)
            assert np.allclose(Jp[:, i], (P[:3, 3] - Q[:3, 3]) / (2 * h), atol=1e-5)
            assert np.allclose(Jz[:, i], (P[:3, 2] - Q[:3, 2]) / (2 * h), atol=1e-7)
    Jc = m.cable_jacobian(MODEL, alpha)
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-6
        fd = (m.cable_lengths(MODEL, alpha + e) - m.cable_lengths(MODEL, alpha - e)) / 2e-6
        assert np.allclose(Jc[:, i], fd, atol=1e-6)


def test_batched_fk_matches_single_and_frames_are_rigid() -> None:
    rng = np.random.default_rng(1)
    A = rng.uniform(-LIM, LIM, (50, 4))
    P = m.fk_positions(MODEL, A)
    Pt = m.fk_positions(MODEL, A, swab_held=True)
    Lb = m.cable_lengths_batch(MODEL, A)
    for k in range(len(A)):
        T = m.fk(MODEL, A[k])
        assert np.allclose(P[k], T[:3, 3], atol=1e-12)
        assert np.allclose(Pt[k], m.tool_pose(MODEL, A[k], True)[:3, 3], atol=1e-12)
        assert np.allclose(Lb[k], m.cable_lengths(MODEL, A[k]), atol=1e-12)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_tool_point_and_swab_extend_along_tip_axis() -> None:
    a = np.array([0.4, 0.2, -0.6, 0.9])
    T = m.fk(MODEL, a)
    assert np.allclose(m.tool_pose(MODEL, a)[:3, 3], T[:3, 3] + 12.0 * T[:3, 2])
    assert np.allclose(m.tool_pose(MODEL, a, True)[:3, 3], T[:3, 3] + 162.0 * T[:3, 2])
    assert np.allclose(m.camera_pose(MODEL, a)[:3, 3], T[:3, :3] @ [12.0, 0, 4.0] + T[:3, 3])


def test_backbone_passes_through_section_frames() -> None:
    a = np.array([0.4, -0.8, 1.1, -0.3])
    pts, idx = m.backbone(MODEL, a, 8)
    frames = m.section_frames(MODEL, a)
    assert idx.tolist()[0] == 0 and len(idx) == 5
    for i in range(4):
        assert np.allclose(pts[idx[i + 1]], frames[i][:3, 3])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert seg.sum() <= MODEL.S.sum() + MODEL.d.sum() + 1e-9  # chords never exceed the arc


@pytest.mark.parametrize(
    ("alpha", "match"),
    [
        ([0.0, 0.0, 0.0], r"shape \(4,\)"),
        ([0.0, np.nan, 0.0, 0.0], "section s2 is not finite"),
        ([np.inf, 0, 0, 0], "section s1 is not finite"),
        ([0, 0, 0, 1.5], "section s4 = 85.9437 deg"),
    ],
)
def test_bad_alpha_is_rejected(alpha: list[float], match: str) -> None:
    for f in (m.fk, m.cable_lengths, m.section_frames, m.cable_jacobian, m.jacobian):
        with pytest.raises(ValueError, match=match):
            f(MODEL, alpha)
    with pytest.raises(ValueError):
        m.fk_positions(MODEL, [alpha])


def test_bad_batch_and_cable_inputs() -> None:
    with pytest.raises(ValueError, match="row 3 section s3"):
        A = np.zeros((5, 4))
        A[3, 2] = -2.0
        m.fk_positions(MODEL, A)
    with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
        m.fk_positions(MODEL, np.zeros(4))
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        m.cable_fk(MODEL, np.zeros(7))
    with pytest.raises(ValueError, match="c4 is not finite"):
        m.cable_fk(MODEL, [60, 60, 124, np.nan, 184, 184, 248, 248])
    with pytest.raises(ValueError, match="samples_per_section"):
        m.backbone(MODEL, np.zeros(4), 0)


BASE = Path(DEFAULT_CONFIG).read_text()


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("arc_length_mm = 50.0     #", "arc_length_mm = -50.0     #", "arc_length_mm"),
        ("max_bend_deg = 85.0\ncables", "max_bend_deg = 85.0\nbogus = 1\ncables", "bogus"),
        ('name = "c8"', 'name = "c7"', "cable names must be unique"),
        ("phi_deg = 290.0", "phi_deg = 110.0", "no antagonistic lever arm"),
        ("motor = 7", "motor = 6", "motor indices"),
        ("cup_length_mm = 12.0", "cup_length_mm = 1e9", "cup_length_mm"),
        ("[tool]", "[tool\n", "malformed TOML"),
    ],
)
def test_bad_config_names_file_and_field(tmp_path: Path, old: str, new: str, match: str) -> None:
    assert old in BASE
    p = tmp_path / "bad.toml"
    p.write_text(BASE.replace(old, new, 1))
    with pytest.raises(ValueError, match=match) as e:
        load_robot(p)
    assert "bad.toml" in str(e.value)


def test_section_count_and_missing_file(tmp_path: Path) -> None:
    cut = BASE[: BASE.index('[[sections]]\nname = "s4"')] + BASE[BASE.index("[tool]") :]
    p = tmp_path / "three.toml"
    p.write_text(cut)
    with pytest.raises(ValueError, match="exactly 4 sections"):
        load_robot(p)
    with pytest.raises(ValueError, match="cannot read"):
        load_robot(tmp_path / "missing.toml")
    assert isinstance(RobotModel.from_robot(load_robot(DEFAULT_CONFIG)), RobotModel)
