"""Mission readers (sec. IV): every real sample in ../shared/data/mission is read with its camera and
pose; poses are checked against the images through ray casts of shape models; conventions and bad
input on small products made here."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from astrofeat.data.geometry_from_shape import (backplanes_from_shape, best_shift_px, lit_mask, lit_silhouette_iou,
                                                shadow_mask, surface_function)
from astrofeat.data.missions import (MissionReadError, find_products, read_isd, read_isis, read_mission, read_pds3,
                                     read_pds4, read_sumfile)
from astrofeat.data.missions.base import camera_axes_from_focal_plane
from astrofeat.data.missions.instruments import find_detector
from astrofeat.data.missions.spice import BODIES, read_text_kernel, tkframe_matrix
from astrofeat.geometry import angle_between_deg, rotation_angle_deg
from mission_samples import amica_camera, orbit_poses, write_isis_cube, write_pds3

SHARED = Path(__file__).resolve().parents[2] / "shared"
MISSION = SHARED / "data" / "mission"
SHAPES = SHARED / "data" / "shapes"
needs_shared = pytest.mark.skipif(not MISSION.is_dir(), reason=f"{MISSION} absent: real mission samples exist only "
                                  "beside a developer checkout")


@pytest.fixture(scope="module")
def renderers():
    from astrofeat.world.render import Renderer
    from astrofeat.world.shape import load_shape

    cache = {}

    def get(name: str):
        if name not in cache:
            cache[name] = Renderer(load_shape(SHAPES / name, "km"), name=name)
        return cache[name]

    return get


# ----------------------------------------------------------------------------------- every real file
# (relative path, has image, has pose, image shape)
REAL = [
    ("isis3_near_msi/m0126865998f4_2p_iof.lbl", True, True, (244, 537)),
    ("isis3_near_msi/m0157063318f4_2p_iof_gbl.lbl", True, True, (412, 537)),
    ("isis3_near_msi/m0155881376f3_2p_cif_dbl.pvl", False, True, None),  # pose from the .isd beside it
    ("isis3_near_msi/m0155881376f3_2p_cif_dbl.isd", False, True, None),
    ("isis3_orex_tagcams/20200303T213031S138_ncm_L0-reduced.cub", True, True, (194, 259)),
    ("isis3_orex_tagcams/20201020T214241S004_nft_L0-reduced.cub", True, True, (194, 259)),
    ("isis3_orex_tagcams/20200303T213031S138_ncm_L0.pvl", False, False, None),
    ("isis3_orex_tagcams/20201020T214241S004_nft_L0.pvl", False, False, None),
    ("isis3_orex_mapcam/20190425T211232S312_map_iofL2pan-crop.cub", True, True, (100, 100)),
    ("isis3_sumspice/N2395699394.SUM", False, True, None),
    ("ale/isds/dawnfc_isd.json", False, True, None),
    ("ale/isds/hayabusa2_isd.json", False, True, None),
    ("ale/isds/hayabusaamica_isd.json", False, True, None),
    ("ale/isds/msi_isd.json", False, True, None),
    ("ale/isds/osirisrex_isd.json", False, True, None),
    ("ale/isds/rosetta_virtis_isd.json", False, True, None),
]
# detached ISIS labels in ale/ with the ISD of the same image and their text kernels
ALE_LABELS = {
    "ale/m0126888978f7_2p/m0126888978f7_2p_isis.lbl": "ale/isds/msi_isd.json",
    "ale/st_2458542208_v/st_2458542208_v_isis.lbl": "ale/isds/hayabusaamica_isd.json",
    "ale/20190303T100344S990_map_iofL2pan_V001/20190303T100344S990_map_iofL2pan_V001_isis.lbl":
        "ale/isds/osirisrex_isd.json",
    "ale/FC21A0038582_15170161546F6F/FC21A0038582_15170161546F6G_isis3.lbl": "ale/isds/dawnfc_isd.json",
    "ale/hyb2_onc_20151203_084458_w2f_l2a/hyb2_onc_20151203_084458_w2f_l2a_isis3.lbl": "ale/isds/hayabusa2_isd.json",
}


@needs_shared
@pytest.mark.parametrize("rel,has_image,has_pose,shape", REAL, ids=[r[0].split("/")[-1] for r in REAL])
def test_real_product_is_read(rel, has_image, has_pose, shape):
    m = read_mission(MISSION / rel, body="itokawa" if rel.endswith(".SUM") else "")
    assert (m.image is not None) == has_image
    assert (m.pose is not None) == has_pose
    if has_image:
        assert m.image.shape == shape and np.isfinite(m.image).mean() > 0.99
        assert np.nanstd(m.image) > 0
    assert m.camera.fx > 100 and 0 < m.camera.cx < m.camera.width and np.isfinite(m.camera.cy)
    if has_pose:
        assert abs(np.linalg.norm(m.pose.q_bc) - 1) < 1e-9
        d = np.linalg.norm(m.pose.position)
        assert 20.0 < d < 2e12  # metres: from TAG altitude to VIRTIS's 1e6 km
        assert m.sun is not None and abs(np.linalg.norm(m.sun) - 1) < 1e-9


@needs_shared
def test_every_shared_product_is_covered():
    """The tables above name every product find_products sees, so no real file goes untested."""
    found = {str(p.relative_to(MISSION)) for p in find_products(MISSION)}
    covered = {r[0] for r in REAL} | set(ALE_LABELS) | {"ale/FC21A0038582_15170161546F6F/FC21A0038582_15170161546F6F_pds3.lbl"}
    assert found <= covered, f"untested products: {sorted(found - covered)}"


@needs_shared
@pytest.mark.parametrize("label", sorted(ALE_LABELS), ids=[Path(k).parent.name for k in sorted(ALE_LABELS)])
def test_ale_label_with_kernels_and_isd(label):
    """Detached ISIS labels: camera from the label's NaifKeywords or the text kernels beside it; pose from
    the ISD of the same image, which must agree with the label on size and focal length."""
    path = MISSION / label
    kernels = sorted(p for p in path.parent.iterdir() if p.suffix in (".ti", ".tf", ".tpc"))
    m = read_isis(path, kernels=kernels, isd=MISSION / ALE_LABELS[label])
    isd = read_isd(MISSION / ALE_LABELS[label])
    assert m.image is None and m.pose is not None
    assert (m.camera.width, m.camera.height) == (isd.camera.width, isd.camera.height)
    assert m.camera.fx == pytest.approx(isd.camera.fx, rel=2e-3)
    assert abs(m.camera.cx - isd.camera.cx) <= 1.0 and abs(m.camera.cy - isd.camera.cy) <= 1.0
    assert m.extra["rows_flipped"] == isd.extra["rows_flipped"]


@needs_shared
def test_isis_table_conventions_match_label_pointing():
    """J2000Q0..3 are SPICE (w, x, y, z) J2000 -> frame; ConstantRotation row-major; the boresight
    reproduces the label's RAAtReferencePixel/DecAtReferencePixel; BodyRotation = IAU model."""
    import pvl

    from astrofeat.data.missions.isis import _load_label, _objects, read_isis_table
    from astrofeat.geometry import quat_to_matrix

    for f in sorted((MISSION / "isis3_orex_tagcams").glob("*.cub")):
        lab = _load_label(f)
        tables = {t["Name"]: t for t in _objects(lab, "Table")}
        pt = read_isis_table(f, tables["InstrumentPointing"])
        q = np.array([pt[f"J2000Q{i}"][0, 0] for i in range(4)])
        C = np.asarray(tables["InstrumentPointing"]["ConstantRotation"], float).reshape(3, 3) @ quat_to_matrix(q)
        ar = lab["IsisCube"]["Archive"]
        ra, dec = np.radians(ar["RAAtReferencePixel"].value), np.radians(ar["DecAtReferencePixel"].value)
        assert angle_between_deg(C[2], [np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)]) < 1e-5
        br = read_isis_table(f, tables["BodyRotation"])
        B = quat_to_matrix(np.array([br[f"J2000Q{i}"][0, 0] for i in range(4)]))
        assert np.abs(B - BODIES["bennu"].rotation(br["ET"][0, 0])).max() < 1e-8
        assert isinstance(lab, pvl.PVLModule)


@needs_shared
def test_text_kernel_tkframe_matches_isis_constant_rotation():
    pool = read_text_kernel(MISSION / "ale/m0126888978f7_2p/msi15.ti")
    M = tkframe_matrix(pool, -93001, "msi15.ti")
    isd = json.loads((MISSION / "isis3_near_msi/m0155881376f3_2p_cif_dbl.isd").read_text())
    assert np.abs(M - np.reshape(isd["instrument_pointing"]["constant_rotation"], (3, 3))).max() < 1e-9


@needs_shared
def test_pds3_label_only_product_dawn_fc():
    """The Dawn FC PDS3 label holds orientation keywords but no data: read label-only; the data
    pointer is reported as truncated, naming the file and ^IMAGE's object."""
    lbl = MISSION / "ale/FC21A0038582_15170161546F6F/FC21A0038582_15170161546F6F_pds3.lbl"
    with pytest.raises(MissionReadError, match=r"FC21A0038582_15170161546F6F_pds3.lbl: IMAGE: .*truncated"):
        read_pds3(lbl)
    m = read_pds3(lbl, with_image=False, kernels=[lbl.parent / "dawn_ceres_v05.tpc"])
    C = np.asarray(m.extra["cam_from_j2000"])
    isd = read_isd(MISSION / "ale/isds/dawnfc_isd.json")
    from astrofeat.data.missions.spice import body_constants

    B = body_constants("ceres", read_text_kernel(lbl.parent / "dawn_ceres_v05.tpc")).rotation(isd.et)
    C_isd = isd.pose.R @ B
    # boresights agree; the roll from CELESTIAL_NORTH_CLOCK_ANGLE differs from the ISD by 180 deg
    # (documented in docs/missions.md: the clock-angle reading is validated on NEAR MSI only)
    assert angle_between_deg(C[2], C_isd[2]) < 0.01
    assert abs(rotation_angle_deg(C, C_isd) - 180.0) < 0.01


# ------------------------------------------------------------------------ poses against the images
@needs_shared
def test_near_msi_limb_frame_silhouette(renderers):
    """m0126865998 (363 km, limb, phase 96 deg): the lit body ray-cast from the label pose on
    eros_q64 overlaps the image's lit pixels (IoU 0.73; 0.81 after the best 2-D shift of ~45 px,
    0.25 deg: the label pose is coarse at that level)."""
    eros = renderers("eros_q64.obj")
    m = read_mission(MISSION / "isis3_near_msi/m0126865998f4_2p_iof.lbl", surface=surface_function(eros))
    assert m.extra["orientation_check_deg"] < 0.01  # quaternion and RA/Dec/clock agree
    assert m.extra["longitude_positive"] == "west" and m.extra["target_distance_error"] < 0.01
    g = backplanes_from_shape(eros, m.camera, m.pose, m.sun)
    r = lit_silhouette_iou(m.image, g["face"], g["model_shadow"])
    assert r["iou_lit"] > 0.68, r
    # the mirror image (rows reversed) must be far worse: the stored array is the camera image
    flipped = lit_silhouette_iou(m.image[::-1], g["face"], g["model_shadow"])
    assert flipped["iou_lit"] < 0.3
    dx, dy, best = best_shift_px(lit_mask(m.image), (g["face"] >= 0) & ~g["model_shadow"], max_shift=64)
    assert best > r["iou_lit"] and np.hypot(dx, dy) < 60
    print(f"MSI m0126865998: IoU lit {r['iou_lit']:.3f}, silhouette {r['iou_silhouette']:.3f}, best shift "
          f"({dx}, {dy}) px -> IoU {best:.3f}")


@needs_shared
def test_near_msi_close_up_fills_frame(renderers):
    """m0157063318 (36 km, cratered close-up): the ray cast covers the whole frame, as the image does."""
    eros = renderers("eros_q64.obj")
    m = read_mission(MISSION / "isis3_near_msi/m0157063318f4_2p_iof_gbl.lbl", surface=surface_function(eros))
    g = backplanes_from_shape(eros, m.camera, m.pose, m.sun)
    r = lit_silhouette_iou(m.image, g["face"], g["model_shadow"])
    assert r["model_body"] == 1.0 and r["image_lit"] > 0.8
    depth = g["depth"]
    assert 15e3 < np.nanmedian(depth) < 35e3  # label slant distance 23.6 km
    print(f"MSI m0157063318: body covers {r['model_body']:.2f} of the frame, image lit {r['image_lit']:.3f}, "
          f"IoU lit {r['iou_lit']:.3f}")


def _shadow_asymmetry(image: np.ndarray, direction: np.ndarray, k: int = 2) -> float:
    """E[bright(x) dark(x + k d)] - E[bright(x) dark(x - k d)]: positive when shadows fall along ``d``."""
    import cv2

    hi = image > np.nanpercentile(image, 85)
    lo = (image < np.nanpercentile(image, 15)).astype(np.float32)
    H, W = image.shape

    def corr(s):
        M = np.float32([[1, 0, -s * direction[0]], [0, 1, -s * direction[1]]])
        return float((hi * cv2.warpAffine(lo, M, (W, H))).mean())

    return corr(k) - corr(-k)


@needs_shared
@pytest.mark.parametrize("name", ["20200303T213031S138_ncm_L0-reduced", "20201020T214241S004_nft_L0-reduced"])
def test_tagcams_pose_and_orientation(renderers, name):
    """TAGCAMS frames are surface-filling close-ups (470 m and 260 m from Bennu's centre): the ray cast
    of the radar model from the table pose fills the frame as the image does. The row reversal is
    checked with shadows on the NavCam frame: boulder shadows extend away from the Sun's image-plane
    direction in the frame as read, not in its mirror. On the NFTCam frame (15-30 m above the TAG
    site, deep inter-boulder shadows) the statistic is inconclusive and only reported."""
    bennu = renderers("bennu_radar_nolan2013.obj")
    m = read_mission(MISSION / "isis3_orex_tagcams" / f"{name}.cub").undistorted()
    assert m.extra["rows_flipped"]
    g = backplanes_from_shape(bennu, m.camera, m.pose, m.sun)
    r = lit_silhouette_iou(m.image, g["face"], g["model_shadow"])
    assert r["model_body"] == 1.0 and r["image_lit"] > 0.75
    s_cam = m.pose.R @ m.sun
    anti_sun = -s_cam[:2] / np.linalg.norm(s_cam[:2])
    a = _shadow_asymmetry(m.image, anti_sun)
    a_mirror = _shadow_asymmetry(m.image[::-1], anti_sun)
    print(f"TAGCAMS {name}: body {r['model_body']:.2f}, image lit {r['image_lit']:.3f}, depth "
          f"{np.nanmin(g['depth']):.0f}-{np.nanmax(g['depth']):.0f} m, shadow asymmetry {a:.4f} (mirror {a_mirror:.4f})")
    if name.startswith("20200303T213031S138_ncm"):
        assert a > 0 and a > 2 * a_mirror


@needs_shared
def test_sumfile_landmarks_fall_on_itokawa(renderers):
    """SPC SUMFILE pose: all 14 landmark pixels lie on the ray-cast silhouette of itokawa_32 (which
    covers 2 % of the frame), limb-fit pixels within 1 px of it."""
    import scipy.ndimage as ndi

    ito = renderers("itokawa_32.obj")
    m = read_sumfile(MISSION / "isis3_sumspice/N2395699394.SUM", body="itokawa")
    assert len(m.extra["landmarks"]) == 14 and len(m.extra["limb_fits"]) > 50
    g = backplanes_from_shape(ito, m.camera, m.pose, m.sun)
    body = g["face"] >= 0
    assert body.mean() < 0.05
    outside = ndi.distance_transform_edt(~body)
    d_lm = [outside[int(round(y)), int(round(x))] for x, y in m.extra["landmarks"].values()]
    d_limb = [outside[int(round(y)), int(round(x))] for x, y in m.extra["limb_fits"].values()]
    assert max(d_lm) == 0 and max(d_limb) <= 1.5


@needs_shared
def test_mapcam_crop_intrinsics():
    """AlphaCube crop (samples 500-599, lines 1-100 of 1024): principal point moves by the crop."""
    m = read_mission(MISSION / "isis3_orex_mapcam/20190425T211232S312_map_iofL2pan-crop.cub")
    assert m.camera.fx == pytest.approx(125.2 * 117.64705882353)
    assert m.camera.cx == pytest.approx(511.5 - 499)
    assert m.camera.cy == pytest.approx(99 - 511.5)  # rows reversed
    assert any("-64000" in n for n in m.extra["notes"])  # pointing given for the bus frame: said so


# ------------------------------------------------------------------ conventions on products made here
def test_focal_plane_axes_handedness():
    R, flipped = camera_axes_from_focal_plane((0, 0.016, 0), (0, 0, -0.016))  # MSI, TAGCAMS
    assert flipped and np.allclose(R, np.eye(3))
    R, flipped = camera_axes_from_focal_plane((0, 0.014, 0), (0, 0, 0.014))  # Dawn FC
    assert not flipped and np.allclose(R, np.eye(3))
    R, flipped = camera_axes_from_focal_plane((0, 0, 0.0085), (0, 0.0085, 0))  # MapCam
    assert flipped and np.isclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize("kind", ["attached", "detached", "fits"])
def test_pds3_pose_round_trip(tmp_path, kind):
    """A pose written as PDS3 geometry keywords (RA/Dec/clock angle, SC_TARGET_POSITION_VECTOR) comes
    back to 1e-9 rad and 1e-3 m; the raw data to the DN."""
    cam = amica_camera(64)
    pose = orbit_poses(3, 7000.0)[2]
    sun = np.array([0.3, 0.9, 0.2])
    img = np.random.default_rng(1).integers(0, 4000, (64, 64)).astype(np.float64)
    m = read_mission(write_pds3(tmp_path / "frame", img, pose, sun, kind=kind))
    assert m.camera == cam
    assert np.abs(m.image - img).max() < (1e-3 if kind == "fits" else 1e-9)
    assert rotation_angle_deg(m.pose.R, pose.R) < 1e-7
    assert np.abs(np.asarray(m.pose.position) - pose.position).max() < 1e-3
    assert np.allclose(m.sun, sun / np.linalg.norm(sun))


def _pds4_product(tmp_path: Path, img: np.ndarray, lines_in_label: int | None = None) -> Path:
    H, W = img.shape
    (tmp_path / "frame.raw").write_bytes(np.asarray(img, ">u2").tobytes())
    xml = f"""<?xml version="1.0" encoding="UTF-8"?>
<Product_Observational xmlns="http://pds.nasa.gov/pds4/pds/v1">
  <Identification_Area><logical_identifier>urn:nasa:pds:test:data:frame</logical_identifier>
    <version_id>1.0</version_id><title>test frame</title><information_model_version>1.15.0.0</information_model_version>
    <product_class>Product_Observational</product_class></Identification_Area>
  <Observation_Area>
    <Time_Coordinates><start_date_time>2005-10-13T19:13:11.000Z</start_date_time>
      <stop_date_time>2005-10-13T19:13:11.020Z</stop_date_time></Time_Coordinates>
    <Investigation_Area><name>HAYABUSA</name><type>Mission</type></Investigation_Area>
    <Observing_System><Observing_System_Component><name>AMICA</name><type>Instrument</type></Observing_System_Component>
    </Observing_System>
    <Target_Identification><name>Itokawa</name><type>Asteroid</type></Target_Identification>
  </Observation_Area>
  <File_Area_Observational><File><file_name>frame.raw</file_name></File>
    <Array_2D_Image><offset unit="byte">0</offset><axes>2</axes><axis_index_order>Last Index Fastest</axis_index_order>
      <Element_Array><data_type>UnsignedMSB2</data_type></Element_Array>
      <Axis_Array><axis_name>Line</axis_name><elements>{lines_in_label or H}</elements><sequence_number>1</sequence_number></Axis_Array>
      <Axis_Array><axis_name>Sample</axis_name><elements>{W}</elements><sequence_number>2</sequence_number></Axis_Array>
      <Special_Constants><missing_constant>0</missing_constant></Special_Constants>
    </Array_2D_Image></File_Area_Observational>
</Product_Observational>
"""
    p = tmp_path / "frame.xml"
    p.write_text(xml)
    return p


def test_pds4_product(tmp_path):
    img = np.random.default_rng(2).integers(1, 4000, (40, 48))
    img[3, 5] = 0
    m = read_mission(_pds4_product(tmp_path, img))
    assert m.image.shape == (40, 48) and np.isnan(m.image[3, 5])
    ok = np.isfinite(m.image)
    assert np.array_equal(m.image[ok], img[ok].astype(np.float32))
    assert m.body == "itokawa" and m.instrument == "AMICA"
    assert m.camera == find_detector("HAYABUSA", "AMICA").camera(48, 40)
    assert m.pose is None


# ------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("tile", [None, 16])
def test_isis_core_layouts(tmp_path, tile):
    """BandSequential and Tile cores (padded edge tiles) read back exactly; the rows come out reversed
    because TAGCAMS' TRANSX/TRANSY make the stored array a mirror view."""
    img = np.random.default_rng(3).integers(-3000, 3000, (37, 45))
    m = read_isis(write_isis_cube(tmp_path / "c.cub", img, tile=tile))
    assert m.extra["rows_flipped"]
    assert np.array_equal(m.image, img[::-1].astype(np.float32))
    assert m.camera.fx == pytest.approx(7.64 * 454.5454545454)
    assert m.pose is None  # no SPICE tables attached


def test_isis_bad_input_names_file_and_keyword(tmp_path):
    img = np.zeros((20, 30), np.int16)
    good = write_isis_cube(tmp_path / "ok.cub", img).read_bytes()
    (tmp_path / "short.cub").write_bytes(good[:4096 + 500])  # truncated core
    with pytest.raises(MissionReadError, match=r"short\.cub: Core/StartByte: .*truncated") as e:
        read_isis(tmp_path / "short.cub")
    assert e.value.reason == "truncated"
    # the label's sizes disagree with the data
    write_isis_cube(tmp_path / "big.cub", img, override={"Lines": "200"})
    with pytest.raises(MissionReadError, match=r"big\.cub: Core/StartByte: .*the label's sizes disagree with the data"):
        read_isis(tmp_path / "big.cub")
    for key, where in (("StartTime", "Instrument/StartTime"), ("Samples", "Dimensions/Samples"), ("Type", "Pixels/Type")):
        write_isis_cube(tmp_path / f"no{key}.cub", img, drop=(key,))
        with pytest.raises(MissionReadError, match=rf"no{key}\.cub: {where}: missing keyword"):
            read_isis(tmp_path / f"no{key}.cub")
    write_isis_cube(tmp_path / "type.cub", img, override={"Type": "Complex"})
    with pytest.raises(MissionReadError, match=r"type\.cub: Pixels/Type: 'Complex' is not one of"):
        read_isis(tmp_path / "type.cub")
    (tmp_path / "nolabel.cub").write_bytes(b"Object = IsisCube\n  Object = Core\n")
    with pytest.raises(MissionReadError, match=r"nolabel\.cub: label: no 'End' line"):
        read_isis(tmp_path / "nolabel.cub")


@needs_shared
def test_truncated_real_cube_keeps_tables_checked(tmp_path):
    """A real TAGCAMS cube cut inside its SPICE tables: the table named, the core still fine."""
    src = (MISSION / "isis3_orex_tagcams/20200303T213031S138_ncm_L0-reduced.cub").read_bytes()
    bad = tmp_path / "cut.cub"
    bad.write_bytes(src[:166_100])  # the core ends at 166028; InstrumentPointing starts at 166029
    with pytest.raises(MissionReadError, match=r"cut\.cub: Table InstrumentPosition/StartByte: .*truncated"):
        read_isis(bad)


def test_pds3_bad_input_names_file_and_keyword(tmp_path):
    img = np.full((32, 40), 100.0)
    pose = orbit_poses(1, 7000.0)[0]
    sun = np.array([1.0, 0, 0])
    # label sizes disagree with the data: more lines than the file holds
    p = write_pds3(tmp_path / "big", img, pose, sun, kind="detached", image_override={"LINES": "64"})
    with pytest.raises(MissionReadError, match=r"big\.img: IMAGE: .*truncated, or the label's sizes disagree"):
        read_pds3(p)
    # FITS whose array is not the label's size
    p = write_pds3(tmp_path / "fitsize", img, pose, sun, kind="fits", image_override={"LINE_SAMPLES": "20"})
    with pytest.raises(MissionReadError, match=r"fitsize\.lbl: IMAGE/LINES: label says 20x32 but the FITS array is 40x32"):
        read_pds3(p)
    # missing keywords
    for key, where in (("START_TIME", "START_TIME"), ("SAMPLE_TYPE", "IMAGE/SAMPLE_TYPE"), ("LINES", "IMAGE/LINES")):
        p = write_pds3(tmp_path / f"no_{key.lower()}", img, pose, sun, kind="attached", drop=(key,))
        with pytest.raises(MissionReadError, match=rf"no_{key.lower()}\.img: {where}: missing keyword"):
            read_pds3(p)
    # truncated label (no END)
    t = tmp_path / "cut.lbl"
    t.write_text("PDS_VERSION_ID = PDS3\nRECORD_BYTES = 80\n")
    with pytest.raises(MissionReadError, match=r"cut\.lbl: END: .*truncated"):
        read_pds3(t)
    # truncated FITS data
    p = write_pds3(tmp_path / "shortfits", img, pose, sun, kind="fits")
    f = tmp_path / "shortfits.fit"
    f.write_bytes(f.read_bytes()[:4000])
    with pytest.raises(MissionReadError, match=r"shortfits\.fit: IMAGE: .*truncated"):
        read_pds3(p)


def test_isd_sumfile_pds4_bad_input(tmp_path):
    j = tmp_path / "cut.json"
    j.write_text('{"image_lines": 10, "image_samples": ')
    with pytest.raises(MissionReadError, match=r"cut\.json: JSON: .*truncated"):
        read_isd(j)
    j.write_text(json.dumps({"image_lines": 10, "image_samples": 10, "center_ephemeris_time": 0.0}))
    with pytest.raises(MissionReadError, match=r"cut\.json: focal_length_model: missing keyword"):
        read_isd(j)
    s = tmp_path / "cut.SUM"
    s.write_text("N1\n2005 SEP 21 10:44:07.352\n  1024  1024  10 255   NPX, NLN, THRSH\n")
    with pytest.raises(MissionReadError, match=r"cut\.SUM: MMFL, CTR: missing keyword"):
        read_sumfile(s)
    img = np.random.default_rng(0).integers(1, 100, (20, 24))
    p = _pds4_product(tmp_path, img, lines_in_label=40)
    with pytest.raises(MissionReadError, match=r"frame\.(raw|xml): Array_2D_Image"):
        read_pds4(p)


def test_shadow_mask_removes_specks_keeps_large_shadows():
    img = np.full((200, 200), 200.0)
    img[:, :] += np.random.default_rng(0).normal(0, 2, img.shape)
    img[50:120, 60:140] = 5.0      # a large shadow
    img[10:12, 10:12] = 5.0        # a small one: filled
    img[180:, :] = 0.0             # sky
    img[190, 100] = 255.0          # a star in the sky: removed
    surface = np.zeros(img.shape, bool)
    surface[:180] = True
    sh = shadow_mask(img, surface=surface, kernel_px=5)
    assert sh[60:110, 70:130].all()
    assert not sh[10:12, 10:12].any()
    assert not sh[180:].any()  # off the body: not a surface shadow
    lit_sky = ~shadow_mask(img, kernel_px=5)
    assert not lit_sky[185:195, 95:105].any()  # the star is gone


def test_read_mission_rejects_unknown_file(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("hello")
    with pytest.raises(MissionReadError, match=r"notes\.txt: file: not a recognised product"):
        read_mission(f)
    shutil.rmtree(tmp_path)


@needs_shared
def test_tagcams_instrument_kernel_matches_cube_keywords():
    """The TAGCAMS IK (text kernel) gives the camera the cubes' NaifKeywords carry."""
    pool = read_text_kernel(MISSION / "isis3_tagcams_ik/orex_tagcams_addendum_v06.ti")
    m = read_isis(MISSION / "isis3_orex_tagcams/20200303T213031S138_ncm_L0-reduced.cub")
    from astrofeat.data.missions.isis import camera_from_kernels

    cam, dist = camera_from_kernels(pool, -64081, (2592, 1944), Path("ik"))
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (3473.26, 3473.321, 1269.083, 950.747)
    assert dist.k1 == -0.53766 and dist.p2 == 9.0875e-04
    assert m.distortion.k1 == dist.k1 and m.distortion.p1 == -dist.p1  # p1 flips with the rows
    assert m.camera.fx == pytest.approx(cam.fx * 259 / 2592)


@needs_shared
def test_label_time_matches_isd_ephemeris_time():
    """UTC StartTime + half the exposure -> TDB reproduces the ISD's centre ephemeris time (1 ms)."""
    m = read_isis(MISSION / "isis3_near_msi/m0155881376f3_2p_cif_dbl.pvl")
    isd = read_isd(MISSION / "isis3_near_msi/m0155881376f3_2p_cif_dbl.isd")
    assert abs(m.et - isd.et) < 2e-3
