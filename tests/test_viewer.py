"""export/viewer.html: the payload, decimation, and the page itself in headless Chromium."""

import base64
import json
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest
import trimesh

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import palettes, viewer

CLASSES = ClassRegistry.from_specs([
    "wall|wall|stuff", "floor|floor|stuff", "ceiling|ceiling|stuff",
    "chair|chair|thing", "table|table|thing"])
BACKGROUND = np.array([30, 30, 30])  # the page's #1e1e1e


def octant_sphere(subdivisions=4):
    """A sphere at (5, -2, 1) m: floor below its centre, a chair (instance 3) in the +x+y+z
    octant, a table (instance 5) elsewhere above."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.5)
    v = np.asarray(mesh.vertices)
    chair = (v > 0).all(1)
    semantic = np.where(v[:, 2] < 0, 2, np.where(chair, 4, 5))
    instance = np.where(semantic == 4, 3, np.where(semantic == 5, 5, 0))
    return v + [5.0, -2.0, 1.0], np.asarray(mesh.faces), semantic, instance


def page_payload(path):
    """The JSON object the page embeds."""
    html = path.read_text()
    match = re.search(r"const DATA = (\{.*?\});\n", html, re.S)
    assert match, "no DATA object in the page"
    return json.loads(match.group(1).replace("<\\/", "</"))


def decode(b64, dtype):
    return np.frombuffer(base64.b64decode(b64), dtype)


def test_payload_round_trips_mesh_labels_and_colourings(tmp_path):
    v, f, sem, ins = octant_sphere(2)
    rgb = np.random.default_rng(0).integers(0, 256, (len(v), 3), dtype=np.uint8)
    path = viewer.write_viewer(tmp_path / "viewer.html", v, f, sem, ins, CLASSES, rgb=rgb,
                               max_faces=10**6, title="a <b> title")
    html = path.read_text()
    assert html.count("</script>") == 3  # the error hook, three.js and the app: nothing else
    assert "a &lt;b> title" in html
    data = page_payload(path)
    assert (data["vertices"], data["faces"]) == (len(v), len(f))
    pos = decode(data["positions"], "<f4").reshape(-1, 3)
    np.testing.assert_allclose(pos, v - (v.min(0) + v.max(0)) / 2, atol=1e-5)  # centred
    np.testing.assert_array_equal(decode(data["indices"], "<u4").reshape(-1, 3), f)
    np.testing.assert_array_equal(decode(data["semantic"], "<u2"), sem)
    np.testing.assert_array_equal(decode(data["instance"], "<u2"), ins)
    cols = {k: decode(b, "u1").reshape(-1, 3) for k, b in data["colors"].items()}
    np.testing.assert_array_equal(cols["rgb"], rgb)
    np.testing.assert_array_equal(cols["semantic"], palettes.semantic_colors(sem, CLASSES))
    np.testing.assert_array_equal(cols["panoptic"], palettes.panoptic_colors(sem, ins, CLASSES))
    counts = {c["name"]: c["vertices"] for c in data["classes"]}
    assert counts["chair"] == int((sem == 4).sum()) and counts["wall"] == 0
    assert [(i["id"], i["class"], i["vertices"]) for i in data["instances"]] == \
        [(3, 4, int((ins == 3).sum())), (5, 5, int((ins == 5).sum()))]


def test_page_without_rgb_has_no_rgb_colouring(tmp_path):
    v, f, sem, ins = octant_sphere(1)
    data = page_payload(viewer.write_viewer(tmp_path / "v.html", v, f, sem, ins, CLASSES,
                                            max_faces=10**6))
    assert set(data["colors"]) == {"semantic", "instance", "panoptic"}


def test_decimation_keeps_the_face_budget_shape_and_labels():
    v, f, sem, ins = octant_sphere(5)  # 10242 vertices, 20480 faces
    pos, faces, keep = viewer.cluster_decimate(v, f, 3000)
    assert 300 < len(faces) <= 3000
    assert faces.min() >= 0 and faces.max() < len(pos) == len(keep)
    assert (faces[:, 0] != faces[:, 1]).all() and (faces[:, 1] != faces[:, 2]).all()
    radius = np.linalg.norm(pos - [5.0, -2.0, 1.0], axis=1)
    assert np.abs(radius - 1.5).max() < 0.1  # still the sphere
    # each cluster's labels are those of a vertex in it, so the octants stay apart
    near = np.linalg.norm(v[keep] - pos, axis=1)
    assert near.max() < 0.25
    assert set(np.unique(sem[keep])) == {2, 4, 5}
    same = viewer.cluster_decimate(v, f, len(f))
    assert same[1] is not None and len(same[1]) == len(f)
    with pytest.raises(ValueError, match="viewer_max_faces"):
        viewer.cluster_decimate(v, f, 0)


def test_decimated_page_says_so(tmp_path):
    v, f, sem, ins = octant_sphere(4)
    path = viewer.write_viewer(tmp_path / "v.html", v, f, sem, ins, CLASSES, max_faces=1000)
    data = page_payload(path)
    assert data["faces"] <= 1000 < data["input_faces"] == len(f)
    assert data["input_vertices"] == len(v) > data["vertices"]
    assert "Decimated for this page" in path.read_text()


# ---- the page in headless Chromium ----------------------------------------------------------
def chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("headless Chromium not found (Debian: apt-get install chromium; .ci/run "
                    "installs it where it can): the viewer page was not opened")
    return exe


def open_page(exe, page, tmp_path, fragment, tag):
    """Screenshot (uint8 [600, 800, 3] RGB) and console lines of one page load."""
    png = tmp_path / f"{tag}.png"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={tmp_path / 'chromium-profile'}",
           "--enable-logging=stderr", "--v=0", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", f"--screenshot={png}", "--window-size=800,600",
           "--virtual-time-budget=5000", f"{page.resolve().as_uri()}#{fragment}"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    console = [line for line in run.stderr.splitlines() if ":CONSOLE" in line]
    assert png.is_file(), f"chromium wrote no screenshot (rc {run.returncode}):\n" \
        + run.stderr[-3000:]
    image = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    return image, console


def console_errors(console):
    """Console lines that are errors: the page's own reports, uncaught exceptions, WebGL errors
    (the driver's 'Performance' notes about the screenshot's read-back are not errors)."""
    return [line for line in console
            if "panrecon-viewer error" in line or "panrecon-viewer warn" in line
            or "Uncaught" in line
            or ("WebGL" in line and "GL Driver Message (OpenGL, Performance" not in line)]


def test_page_loads_without_errors_shows_the_mesh_and_names_the_label_under_the_cursor(
        tmp_path):
    exe = chromium()
    v, f, sem, ins = octant_sphere(4)
    rgb = np.full((len(v), 3), 200, np.uint8)
    page = viewer.write_viewer(tmp_path / "viewer.html", v, f, sem, ins, CLASSES, rgb=rgb,
                               max_faces=10**6)
    shots = {}
    # The camera looks at the centre from +x+y+z (viewer frame = world, no up given), so the
    # centre pixel shows the chair octant; the corner shows the background.
    for mode, probe in (("panoptic", "0.5,0.5"), ("semantic", "0.01,0.01"),
                        ("instance", "0.5,0.5")):
        image, console = open_page(exe, page, tmp_path, f"mode={mode}&probe={probe}", mode)
        assert not console_errors(console), "\n".join(console)
        assert any(f"panrecon-viewer ready: {len(v)} vertices, {len(f)} faces, mode {mode}"
                   in line for line in console), "\n".join(console)
        (probed,) = [line for line in console if "panrecon-viewer probe:" in line]
        expected = "background" if probe == "0.01,0.01" else "4 3 chair \u00b7 instance #3"
        assert f"probe: {expected}\"" in probed, probed
        shots[mode] = image
    for mode, image in shots.items():
        mesh_area = image[:, 300:]  # right of the legend panel
        differs = np.abs(mesh_area.astype(int) - BACKGROUND).max(-1) > 12
        assert differs.mean() > 0.25, f"{mode}: only {differs.mean():.1%} of pixels are not " \
            "background: the mesh is not drawn"
        assert differs[:, -20:].mean() < 0.05  # and it fits in the window
    # the colourings are really switched: semantic and instance colours differ on the mesh
    change = np.abs(shots["semantic"][:, 300:].astype(int) - shots["instance"][:, 300:]).max(-1)
    assert (change > 30).mean() > 0.1
    # a legend click (here from the URL) highlights one instance and dims the rest
    image, console = open_page(exe, page, tmp_path, "mode=semantic&focus=instance:3", "focus")
    assert not console_errors(console), "\n".join(console)
    assert any(f"focus instance 3: {int((ins == 3).sum())} vertices highlighted" in line
               for line in console), "\n".join(console)
    dimmed = np.abs(image[:, 300:].astype(int) - shots["semantic"][:, 300:]).max(-1) > 30
    assert 0.05 < dimmed.mean() < 0.9  # the table and floor went dark, the chair did not
