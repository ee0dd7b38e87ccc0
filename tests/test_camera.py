"""The thermal camera (planner/runtime/camera/, docs/camera.md): geometry, ROIs, calibration,
reading ILT and its faults, frames on disk; and the virtual machine's synthetic frames and
injected faults (planner/runtime/virtual/camera.py, frame_faults.py) that the reading is tried on."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as MplPath

from planner.errors import PlannerError
from planner.runtime import camera as cam
from planner.runtime.camera import (
    BAD_FRAME, DEAD, DROPPED, LATE, NONFINITE, SATURATED, CameraParams, RoiError, calibration,
    camera_homography, fit_calibration, load_frame, mm_to_px, planck_calibration, px_to_mm, rasterize,
    read_ilt, roi_from_pixels, roi_from_section, rois_from_sections, save_frame, shoelace_area,
)
from planner.runtime.virtual.camera import NoiseBank, make_background, render_frame
from planner.runtime.virtual.frame_faults import FaultInjector

P = CameraParams()
HOM = camera_homography(P)
CAL = calibration(P)
SIGMA_K = CAL.gain * P.noise_k  # per-pixel noise after calibration
SHAPE = (P.height_px, P.width_px)


def square(cx, cy, half):
    return np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]])


def circle(cx, cy, r, n=64, clockwise=False):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    if clockwise:
        t = -t
    return np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])


# Two parts on the plate as in the paper (symmetric about the camera's view): a 12 mm square
# (the totem's larger sections) and a 20 mm square with a 6 mm hole.
SECTIONS = {
    "totem": [square(-20.0, 5.0, 6.0)],
    "pyramid": [square(22.0, -8.0, 10.0), circle(22.0, -8.0, 3.0, clockwise=True)],
}
ROIS = rois_from_sections(SECTIONS, HOM, P)
BACKGROUND = make_background(HOM, CAL, P)


def frame_for(temps, powder_k=450.0, seed=0, noise=True):
    rng = np.random.default_rng(seed)
    bank = NoiseBank(rng, SHAPE[0] * SHAPE[1], P) if noise else None
    return render_frame(ROIS, temps, powder_k, CAL, rng, P.noise_k, background=BACKGROUND, noise=bank, params=P)


def bound_k(n_pixels, sigmas=5.0):
    # 5 sigma of the mean: ~1e-6 per check, so 100 hypothesis checks do not fail by chance;
    # 1e-3 K covers float32 rounding of radiant temperatures near 700 K (6e-5 K * gain).
    return sigmas * SIGMA_K / math.sqrt(n_pixels) + 1e-3


# --- reading synthetic frames ------------------------------------------------------------------


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    t_totem=st.floats(480.0, 1150.0),
    t_pyramid=st.floats(480.0, 1150.0),
    powder=st.floats(373.15, 473.15),
    seed=st.integers(0, 2**32 - 1),
)
def test_ilt_equals_surface_temperature_within_noise(t_totem, t_pyramid, powder, seed):
    temps = {"totem": t_totem, "pyramid": t_pyramid}
    readings = read_ilt(frame_for(temps, powder, seed), ROIS, CAL, params=P)
    for part, r in readings.items():
        assert r.ok, r.reason
        assert r.n_pixels == r.n_roi  # nothing excluded from a clean frame
        assert abs(r.ilt_k - temps[part]) < bound_k(r.n_pixels)


def test_fresh_noise_path_and_noise_level():
    """Without a noise bank (fresh normals): same accuracy, and the calibrated spread is
    gain * noise_k, i.e. the reader had to undo the powder calibration."""
    temps = {"totem": 923.15, "pyramid": 893.15}
    frame = frame_for(temps, seed=3, noise=False)
    frame = render_frame(ROIS, temps, 450.0, CAL, np.random.default_rng(3), P.noise_k, background=BACKGROUND, params=P)
    for part, r in read_ilt(frame, ROIS, CAL, params=P).items():
        assert abs(r.ilt_k - temps[part]) < bound_k(r.n_pixels)
        assert r.spread_k == pytest.approx(SIGMA_K, rel=0.08)
    # The raw frame is radiant: far below the true temperature (emissivity 1, powder ~0.4).
    assert frame.dtype == np.float32 and frame.shape == SHAPE
    assert frame.reshape(-1)[ROIS[0].index].mean() == pytest.approx(CAL.radiant_k(923.15), abs=0.2)


def test_noise_bank_statistics_and_determinism():
    temps = {"totem": 900.0, "pyramid": 800.0}
    a, b = frame_for(temps, seed=7), frame_for(temps, seed=7)
    assert np.array_equal(a, b)  # bit for bit for a seed
    rng = np.random.default_rng(1)
    bank = NoiseBank(rng, SHAPE[0] * SHAPE[1], P)
    draws = [bank.draw(rng).copy() for _ in range(40)]
    assert all(abs(float(d.std()) - 1.0) < 0.01 and abs(float(d.mean())) < 0.01 for d in draws)
    # Successive frames' noise is not the same pattern.
    assert max(abs(np.corrcoef(draws[i], draws[i + 1])[0, 1]) for i in range(39)) < 0.02


def test_roi_pixels_are_not_mixed_with_powder():
    """The erosion margin (2 px) covers the edge blur (1 px): every read pixel of a noise-free
    frame is exactly the part's radiant temperature, while pixels at the edge are mixed."""
    temps = {"totem": 950.0, "pyramid": 700.0}
    rng = np.random.default_rng(0)
    frame = render_frame(ROIS, temps, 420.0, CAL, rng, 0.0, background=BACKGROUND, params=P)
    flat = frame.reshape(-1)
    for roi in ROIS:
        target = np.float32(CAL.radiant_k(temps[roi.part]))
        assert np.allclose(flat[roi.index], target, atol=1e-3)
        r0, r1, c0, c1 = roi.box
        mixed = (roi.weight > 0) & (roi.weight < 1)
        assert mixed.any()
        patch = frame[r0:r1, c0:c1][mixed]
        powder_max = CAL.radiant_k(420.0) + 1.0
        assert np.all(patch > powder_max - 10.0) and np.all(patch < target)
    # Around the parts, powder cooler than them, with a gradient across the frame.
    assert frame[5, 5] < CAL.radiant_k(420.0) + 1 and frame[5, 5] != frame[5, -5]


# --- calibration -------------------------------------------------------------------------------


@settings(max_examples=50, deadline=None, derandomize=True)
@given(gain=st.floats(0.5, 3.0), offset=st.floats(-500.0, 100.0), seed=st.integers(0, 1000))
def test_fit_calibration_recovers_gain_and_offset(gain, offset, seed):
    rng = np.random.default_rng(seed)
    radiant = np.linspace(293.15, 673.15, 9)
    exact = fit_calibration(radiant, gain * radiant + offset)
    assert exact.gain == pytest.approx(gain, rel=1e-9)
    assert exact.offset_k == pytest.approx(offset, abs=1e-6)
    assert exact.rms_k < 1e-6
    # Noisy pairs (0.5 K) as a thermocouple reading gives: within the least-squares error.
    noisy = fit_calibration(radiant, gain * radiant + offset + rng.normal(0, 0.5, radiant.size))
    assert noisy.gain == pytest.approx(gain, abs=0.02)
    assert abs(noisy.true_k(500.0) - (gain * 500.0 + offset)) < 2.0
    assert exact.radiant_k(exact.true_k(612.3)) == pytest.approx(612.3)


def test_default_calibrations_come_from_the_planck_model():
    """Defaults: the paper's procedure applied to a grey surface in the HD800's 7.5-14 um band,
    emissivity 0.4 (powder, the virtual machine's emissivity_powder) and 0.3 (bare)."""
    for eps, cal in ((0.4, calibration(P, "powder")), (0.3, calibration(P, "bare"))):
        fit = planck_calibration(eps)
        assert fit.gain == pytest.approx(cal.gain, abs=5e-4)
        assert fit.offset_k == pytest.approx(cal.offset_k, abs=0.05)
    # The range 0..500 C radiant reaches past the uncontrolled virtual builds' 1158 K.
    assert CAL.true_k(P.range_max_k) > 1160.0
    # The 650 C reference reads well inside the range, as the paper saw no saturation.
    assert CAL.radiant_k(923.15) < P.range_max_k - 50


def test_fit_calibration_refuses_degenerate_input():
    with pytest.raises(PlannerError, match="two distinct"):
        fit_calibration([500.0, 500.0], [600.0, 700.0])
    with pytest.raises(PlannerError, match="radiant temperatures but"):
        fit_calibration([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(PlannerError, match="not positive"):
        fit_calibration([300.0, 400.0], [700.0, 600.0])


# --- geometry ---------------------------------------------------------------------------------


@settings(max_examples=50, deadline=None, derandomize=True)
@given(
    pts=st.lists(st.tuples(st.floats(-60, 60), st.floats(-60, 60)), min_size=1, max_size=20),
    tilt=st.floats(-1e-3, 1e-3),
)
def test_homography_round_trip(pts, tilt):
    xy = np.array(pts)
    back = px_to_mm(HOM, mm_to_px(HOM, xy))
    assert np.allclose(back, xy, atol=1e-9)
    # An explicit matrix from the config (any invertible one with the plate in front).
    m = [3.0, 0.2, 256.0, 0.1, -2.9, 190.0, tilt, 6e-4, 1.0]
    hom = camera_homography(CameraParams(homography=m))
    assert np.allclose(px_to_mm(hom, mm_to_px(hom, xy)), xy, atol=1e-8)


def test_pinhole_geometry():
    centre = mm_to_px(HOM, np.array([[P.aim_x_mm, P.aim_y_mm]]))[0]
    assert np.allclose(centre, [(P.width_px - 1) / 2, (P.height_px - 1) / 2])
    a = P.fov_half_mm
    corners = mm_to_px(HOM, square(0.0, 0.0, a))
    assert np.all(corners[:, 0] >= -0.5 - 1e-9) and np.all(corners[:, 0] <= P.width_px - 0.5 + 1e-9)
    assert np.all(corners[:, 1] >= -0.5 - 1e-9) and np.all(corners[:, 1] <= P.height_px - 0.5 + 1e-9)
    # The square just fits: it touches the frame's edge (the near side, largest in perspective).
    assert np.isclose(corners[:, 1].max(), P.height_px - 0.5)
    # +x is to the right; +y (away from the camera at -y) is up in the frame.
    p = mm_to_px(HOM, np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]]))
    assert p[1, 0] > p[0, 0] and p[2, 1] < p[0, 1]
    # Foreshortened by sin(74 deg) across rows, ~0.32 mm per pixel at the centre.
    assert 2.8 < HOM.px_per_mm(0.0, 0.0) < 3.4
    assert HOM.px_per_mm(0.0, -50.0) > HOM.px_per_mm(0.0, 50.0)  # nearer is larger
    # A point behind the camera has no pixel.
    assert np.isnan(mm_to_px(HOM, np.array([[0.0, -2000.0]]))).all()


def test_camera_params_validation():
    with pytest.raises(PlannerError, match="9 finite numbers"):
        CameraParams(homography=[1.0] * 8)
    nested = CameraParams(homography=[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    assert nested.homography == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    with pytest.raises(PlannerError, match="range_min_k"):
        CameraParams(range_min_k=800.0)
    with pytest.raises(PlannerError, match="singular"):
        camera_homography(CameraParams(homography=[1.0, 2, 3, 2, 4, 6, 0, 0, 1]))
    # Every key documents itself like a config key (so [camera] can be a config section).
    import dataclasses

    assert all(f.metadata.get("doc") for f in dataclasses.fields(CameraParams))


# --- regions of interest -----------------------------------------------------------------------


def _random_loop(rng, cx, cy, r_lo, r_hi, n):
    t = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(r_lo, r_hi, n)
    return np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10**6), n=st.integers(3, 40), hole=st.booleans())
def test_rasterize_matches_matplotlib_even_odd(seed, n, hole):
    rng = np.random.default_rng(seed)
    cx, cy = rng.uniform(60, 450), rng.uniform(60, 320)
    loops = [_random_loop(rng, cx, cy, 20, 55, n)]
    if hole:
        loops.append(_random_loop(rng, cx, cy, 3, 15, max(n // 2, 3))[::-1])
    box = (int(cy) - 60, int(cy) + 60, int(cx) - 61, int(cx) + 59)
    ours = rasterize(loops, box)
    rows, cols = np.mgrid[box[0]:box[1], box[2]:box[3]]
    centres = np.column_stack([cols.ravel(), rows.ravel()]).astype(float)
    # Even-odd = parity of the number of loops containing the point; each loop alone is a
    # simple polygon, where matplotlib is unambiguous (its compound paths are not even-odd).
    theirs = np.zeros(ours.size, dtype=bool)
    for a in loops:
        theirs ^= MplPath(np.vstack([a, a[:1]]), closed=True).contains_points(centres)
    theirs = theirs.reshape(ours.shape)
    # Pixel centres on an edge may go either way; random vertices make that vanishingly rare.
    assert np.count_nonzero(ours != theirs) <= 1


@pytest.mark.parametrize(
    "loops",
    [
        [square(0.0, 0.0, 10.0)],
        [circle(-15.0, 20.0, 8.0)],
        [square(25.0, -20.0, 12.0), circle(25.0, -20.0, 5.0, clockwise=True)],
        [np.array([[-40.0, -40.0], [-10.0, -45.0], [-20.0, -25.0], [-35.0, -15.0]])],
    ],
    ids=["square", "circle", "square-with-hole", "quad"],
)
def test_roi_area_matches_projected_polygon(loops):
    roi = roi_from_section("p", loops, HOM, P)
    projected = [mm_to_px(HOM, a) for a in loops]
    assert roi.area_px2 == pytest.approx(shoelace_area(projected))
    assert roi.footprint_px == pytest.approx(roi.area_px2, rel=0.025)
    assert 0 < roi.n_pixels < roi.footprint_px  # eroded
    assert roi.mask().sum() == roi.n_pixels


def test_roi_hole_is_not_read():
    roi = next(r for r in ROIS if r.part == "pyramid")
    centre = mm_to_px(HOM, np.array([[22.0, -8.0]]))[0]
    u, v = int(round(centre[0])), int(round(centre[1]))
    assert not roi.mask()[v, u]
    assert roi.mask()[v, u + int(5 * HOM.px_per_mm(22.0, -8.0))]  # between hole and outer edge


def test_roi_from_explicit_pixel_polygon():
    roi = roi_from_pixels("p", [np.array([[99.5, 99.5], [140.5, 99.5], [140.5, 130.5], [99.5, 130.5]])], P)
    # Pixels 100..140 x 100..130 (41 x 31) exactly, eroded by 2 px each side.
    assert roi.footprint_px == 41 * 31
    assert roi.n_pixels == 37 * 27


def test_roi_refusals():
    with pytest.raises(RoiError, match="not inside the 512 x 384 frame"):
        roi_from_section("far", [square(150.0, 0.0, 5.0)], HOM, P)
    with pytest.raises(RoiError, match="not inside"):
        roi_from_section("edge", [square(0.0, -55.0, 10.0)], HOM, P)  # partly outside
    with pytest.raises(RoiError, match=r"0 pixels after eroding 2 px"):
        roi_from_section("neck", [square(0.0, 0.0, 0.2)], HOM, P)  # the totem's 0.4 mm neck
    with pytest.raises(RoiError, match="roi_min_pixels"):
        roi_from_section("small", [square(0.0, 0.0, 1.0)], HOM, P)
    with pytest.raises(RoiError, match="behind the camera"):
        roi_from_section("behind", [square(0.0, -2000.0, 5.0)], HOM, P)
    with pytest.raises(RoiError, match="no cross-section"):
        roi_from_section("none", [], HOM, P)
    with pytest.raises(RoiError, match="n >= 3"):
        roi_from_section("line", [np.array([[0.0, 0.0], [1.0, 1.0]])], HOM, P)
    assert issubclass(RoiError, PlannerError)


# --- faults --------------------------------------------------------------------------------------

TEMPS = {"totem": 923.15, "pyramid": 893.15}


def _clean():
    return frame_for(TEMPS, seed=11)


def _assert_fault(readings, code, *words):
    for r in readings.values():
        assert not r.ok and r.fault == code and r.ilt_k is None, r
        for w in words:
            assert w in r.reason, r.reason


@pytest.mark.parametrize(
    "kind, code, words",
    [
        ("dropped", DROPPED, ("no frame",)),
        ("late", LATE, ("older than its request", "camera.max_frame_age_s")),
        ("nan", NONFINITE, ("NaN or inf", "camera.nonfinite_fraction_max")),
        ("inf", NONFINITE, ("NaN or inf",)),
        ("dead", DEAD, ("dead", "camera.dead_fraction_max")),
        ("saturated", SATURATED, ("top of the range", "unknown")),
    ],
)
def test_each_injected_fault_is_reported(kind, code, words):
    inj = FaultInjector({3: kind}, seed=5, range_max_k=P.range_max_k)
    clean = _clean()
    keep = clean.copy()
    frame, t = inj.apply(3, clean, 100.0)
    assert np.array_equal(clean, keep)  # the renderer's buffer is not touched
    _assert_fault(read_ilt(frame, ROIS, CAL, params=P, frame_time_s=t, request_time_s=100.0), code, *words)
    # Other snapshots pass through unchanged.
    same, t2 = inj.apply(4, clean, 100.0)
    assert same is clean and t2 == 100.0


@pytest.mark.parametrize("kind, field", [("nan", "n_nonfinite"), ("inf", "n_nonfinite"), ("dead", "n_dead")])
def test_few_bad_pixels_are_excluded_not_averaged(kind, field):
    """2 % NaN or dead pixels (under the 5 % limits) are left out: a plain mean of a frame with
    2 % of its pixels stuck at 0 K would read ~14 K low; this one stays within the noise."""
    frame, _ = FaultInjector({0: kind}, seed=2, bad_fraction=0.02).apply(0, _clean(), 0.0)
    for part, r in read_ilt(frame, ROIS, CAL, params=P).items():
        assert r.ok, r.reason
        assert getattr(r, field) > 0 and r.n_pixels == r.n_roi - getattr(r, field)
        assert abs(r.ilt_k - TEMPS[part]) < bound_k(r.n_pixels)


def test_dead_pixels_stuck_at_a_plausible_constant_are_outliers():
    frame = _clean()
    roi = ROIS[0]
    stuck = roi.index[::40]  # 2.5 % of the ROI stuck 20 K (radiant) below the scene
    frame.reshape(-1)[stuck] = CAL.radiant_k(TEMPS[roi.part]) - 20.0
    r = read_ilt(frame, ROIS, CAL, params=P)[roi.part]
    assert r.ok and r.n_dead == stuck.size
    assert abs(r.ilt_k - TEMPS[roi.part]) < bound_k(r.n_pixels)


def test_saturation_of_one_part_only():
    """A part hotter than the range's top (1175 K true) saturates; the other still reads."""
    frame = frame_for({"totem": 1250.0, "pyramid": 893.15}, seed=1)
    r = read_ilt(frame, ROIS, CAL, params=P)
    assert r["totem"].fault == SATURATED and r["totem"].ilt_k is None
    assert r["pyramid"].ok and abs(r["pyramid"].ilt_k - 893.15) < bound_k(r["pyramid"].n_pixels)


def test_frame_level_faults():
    _assert_fault(read_ilt(np.zeros((10, 10), np.float32), ROIS, CAL, params=P), BAD_FRAME, "expected a 384 x 512")
    _assert_fault(read_ilt("frame.npy", ROIS, CAL, params=P), BAD_FRAME)
    _assert_fault(read_ilt(np.zeros(SHAPE, np.float32), ROIS, CAL, params=P), DEAD)  # a dark frame
    # Late only when both stamps are known; a frame from just before the request is fine.
    assert all(r.ok for r in read_ilt(_clean(), ROIS, CAL, params=P, frame_time_s=99.8, request_time_s=100.0).values())
    _assert_fault(read_ilt(_clean(), ROIS, CAL, params=P, frame_time_s=float("nan"), request_time_s=1.0), LATE)


def test_fault_injector_is_deterministic_and_checked():
    a, _ = FaultInjector({1: "dead"}, seed=9).apply(1, _clean(), 0.0)
    b, _ = FaultInjector({1: "dead"}, seed=9).apply(1, _clean(), 0.0)
    c, _ = FaultInjector({1: "dead"}, seed=10).apply(1, _clean(), 0.0)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(ValueError, match="unknown fault kinds"):
        FaultInjector({0: "smoke"})


# --- frames on disk --------------------------------------------------------------------------------


def test_save_and_load_frame(tmp_path):
    frame = _clean()
    path = save_frame(tmp_path / "snap.npy", frame)
    assert np.array_equal(load_frame(path, P), frame)
    assert [p.name for p in tmp_path.iterdir()] == ["snap.npy"]  # no temporary file left
    save_frame(path, frame + 1)  # atomic replace of an existing frame
    assert np.array_equal(load_frame(path, P), frame + 1)


def test_load_frame_errors(tmp_path):
    with pytest.raises(PlannerError, match="frame file not found"):
        load_frame(tmp_path / "missing.npy", P)
    np.save(tmp_path / "small.npy", np.zeros((100, 100), np.float32))
    with pytest.raises(PlannerError, match=r"100 x 100 px, expected 384 x 512"):
        load_frame(tmp_path / "small.npy", P)
    (tmp_path / "junk.npy").write_bytes(b"not a numpy file at all")
    with pytest.raises(PlannerError, match="not a readable .npy frame"):
        load_frame(tmp_path / "junk.npy", P)
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(PlannerError, match="not a readable"):
        load_frame(tmp_path / "obj.npy", P)
    with pytest.raises(PlannerError, match="unsupported frame format .png"):
        load_frame(tmp_path / "x.png", P)
    with pytest.raises(PlannerError, match="saved as .npy"):
        save_frame(tmp_path / "x.tiff", _clean())


def test_load_tiff_frame(tmp_path):
    tifffile = pytest.importorskip("tifffile", reason="TIFF frames need the optional tifffile package "
                                                      "(pip install tifffile); not installed, so not tested")
    frame = _clean()
    tifffile.imwrite(tmp_path / "snap.tiff", frame)
    assert np.array_equal(load_frame(tmp_path / "snap.tiff", P), frame)
    r = read_ilt(load_frame(tmp_path / "snap.tiff", P), ROIS, CAL, params=P)
    assert all(x.ok for x in r.values())


def test_module_exports_fault_codes():
    assert set(cam.FAULTS) >= {DROPPED, BAD_FRAME, LATE, NONFINITE, SATURATED, DEAD}
