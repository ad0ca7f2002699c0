"""The browser viewer: colour scales, snapshots, `tdem view` errors, and the live
viewer in a real headless Chromium (software WebGL).

The browser tests need Chromium (.ci/install-browser.sh installs it) and are
skipped without it. They drive the page through the DevTools protocol: the
viewer's ``--status-file`` says what the server side sees (connected clients,
steps, displacement, plot points, paused), and the Pause button is clicked in
the page itself, so the GUI callback path is what gets tested.
"""
from __future__ import annotations

import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tdem.engine.bond_law import failure_ratio
from tdem.errors import DataError
from tdem.viewer import colours
from tdem.viewer.app import CurveHistory, WallGeometry, loading_force_N
from tdem.viewer.browser import HeadlessBrowser, find_chromium
from tdem.output.geometry import plane_axes, quat_z_to, rotation_matrix, wall_corners
from tdem.output.snapshots import (SnapshotWriter, read_snapshots, snapshot_indices,
                                write_snapshot, write_snapshot_bonds)

REPO = Path(__file__).resolve().parents[1]
MINI_SCENE = REPO / "scenes" / "orss_mini.toml"


# ------------------------------------------------------------------ pure parts


def test_bond_colour_scale_hits_its_stops_and_interpolates_linearly():
    stops = colours._BOND_RGB
    got = colours.bond_ratio_rgb(np.array([0.0, 0.25, 1.0, 1.7, -0.3, np.nan]))
    assert np.array_equal(got[0], stops[0].astype(np.uint8))
    assert np.array_equal(got[1], stops[1].astype(np.uint8))
    assert np.array_equal(got[2], stops[-1].astype(np.uint8))
    assert np.array_equal(got[3], stops[-1].astype(np.uint8))      # above 1: clipped, not wrapped
    assert np.array_equal(got[4], stops[0].astype(np.uint8))
    assert np.array_equal(got[5], stops[0].astype(np.uint8))       # NaN drawn as unloaded
    mid = colours.bond_ratio_rgb(np.array([0.125]))[0]
    expected = np.rint(0.5 * (stops[0] + stops[1])).astype(int)
    assert np.all(np.abs(mid.astype(int) - expected) <= 1)


def test_speed_and_region_colours():
    top = 0.02
    got = colours.speed_rgb(np.array([0.0, top, 5 * top]), top)
    assert np.array_equal(got[0], colours._SPEED_RGB[0].astype(np.uint8))
    assert np.array_equal(got[1], colours._SPEED_RGB[-1].astype(np.uint8))
    assert np.array_equal(got[2], got[1])
    reg = colours.region_rgb(np.array([1, 2, 0, 7]))
    assert np.array_equal(reg[0], colours.REGION_RGB[1])
    assert np.array_equal(reg[1], colours.REGION_RGB[2])
    assert np.array_equal(reg[3], colours.REGION_RGB[0])            # unknown code: drawn as free
    assert "1 (breaks)" in colours.bond_legend_html()
    assert "mm/s" in colours.speed_legend_html(top)


def test_failure_ratio_is_the_larger_of_the_two_criteria():
    r = failure_ratio(np.array([0.2, 0.9, -0.5]), np.array([0.5, -0.3, 0.1]))
    assert np.allclose(r, [0.5, 0.9, 0.1])


@pytest.mark.parametrize("normal", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, 2, 0), (1, 1, 1), (0.3, -0.2, -0.9)])
def test_platen_orientation_turns_z_onto_the_wall_normal(normal):
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    r = rotation_matrix(quat_z_to(n))
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(r @ [0, 0, 1], n, atol=1e-12)
    u, v = plane_axes(n)
    assert np.allclose([u @ n, v @ n, u @ v], 0.0, atol=1e-12)
    c = wall_corners((1.0, 2.0, 3.0), n, (0.04, 0.01))
    assert np.allclose(c.mean(axis=0), [1.0, 2.0, 3.0])
    # shoelace in 3-D: twice the area vector of the quad = the area times the normal
    area_vec = 0.5 * sum(np.cross(c[k], c[(k + 1) % 4]) for k in range(4))
    assert np.allclose(area_vec, 0.04 * 0.01 * n, atol=1e-15)


def test_loading_force_is_the_compression_of_the_loading_platen():
    walls = WallGeometry(names=["floor", "platen"], normals=np.array([[0, 0, 1.0], [0, 0, -1.0]]),
                         sizes_m=np.ones((2, 2)), roles=["", "loading"])
    # particles push the top platen upwards (+z) with 3 N: compression of 3 N
    assert loading_force_N(np.array([[0, 0, -3.0], [0, 0, 3.0]]), walls) == pytest.approx(3.0)
    no_loading = WallGeometry(names=["floor"], normals=np.array([[0, 0, 1.0]]), sizes_m=np.ones((1, 2)), roles=[""])
    assert loading_force_N(np.array([[0, 0, -3.0]]), no_loading) == 0.0


def test_curve_history_stays_bounded_and_keeps_both_ends():
    from tdem.viewer import app

    h = CurveHistory()
    n = 3 * app.PLOT_MAX_POINTS
    for k in range(n):
        h.add(k * 1e-3, float(k), 100 - k // 100)
    x, f, b = h.arrays()
    assert len(x) <= app.PLOT_MAX_POINTS
    assert x[0] == 0.0 and x[-1] == pytest.approx((n - 1) * 1e-3)
    assert np.all(np.diff(x) > 0)                       # uPlot needs increasing x
    assert np.allclose(f, x * 1e3)                      # pairs stay paired after thinning
    h.add(x[-1], f[-1], b[-1])                          # a repeated point is not stored twice
    assert len(h) == len(x)


def test_snapshot_indices():
    assert snapshot_indices(1000, 0) == []
    assert snapshot_indices(1000, 1) == [1000]
    assert snapshot_indices(1000, 5) == [0, 250, 500, 750, 1000]


def test_read_snapshots_reports_missing_and_mixed_series(tmp_path):
    with pytest.raises(DataError, match="no snapshots/snap_"):
        read_snapshots(tmp_path)
    with pytest.raises(DataError, match="not a folder"):
        read_snapshots(tmp_path / "nope")
    snap = tmp_path / "snapshots"
    state = dict(position=np.zeros((3, 3)), radius=np.ones(3), region=np.zeros(3, int), velocity=np.zeros((3, 3)))
    write_snapshot_bonds(snap, [0, 1], [1, 2])
    write_snapshot(snap, 0, time_s=0.0, state=state, bond_intact=[True, True], bond_ratio=[0, 0],
                   displacement_mm=0.0, force_N=0.0)
    write_snapshot(snap, 1, time_s=1.0, state=state, bond_intact=[True], bond_ratio=[0],
                   displacement_mm=0.1, force_N=1.0)
    with pytest.raises(DataError, match=r"snap_00001\.npz: 1 bond flags but bonds\.npz lists 2"):
        read_snapshots(tmp_path)


# ----------------------------------------------------------- with the engine


def _mini_scene_path() -> Path:
    if MINI_SCENE.exists():
        return MINI_SCENE
    pytest.skip(f"{MINI_SCENE} is not there yet")


@pytest.fixture(scope="module")
def mini_sim(tmp_path_factory):
    import tdem

    scene = tdem.load_scene(_mini_scene_path())
    return tdem.Simulation.from_scene(scene)


def test_snapshots_round_trip_a_real_run(mini_sim, tmp_path):
    sim = mini_sim
    writer = SnapshotWriter(tmp_path / "snapshots", sim)
    expected = []
    for k in range(3):
        if k:
            sim.step(20)
        st, b = sim.state(), sim.bonds()
        disp, force = 1e3 * sim.loading_displacement_m(), float(k) * 0.5
        writer.write(sim, displacement_mm=disp, force_N=force)
        expected.append((sim.time_s, st, b, disp, force, sim.wall_points_m()))
    writer.close()

    series = read_snapshots(tmp_path)           # the run folder, as `tdem view RUN_DIR` gets it
    assert len(series) == 3
    b0 = expected[0][2]
    assert np.array_equal(series.bond_i, b0.i) and np.array_equal(series.bond_j, b0.j)
    assert series.wall_names == [w.name for w in sim.scene.walls]
    assert np.allclose(series.wall_normals, [w.normal for w in sim.scene.walls])
    assert series.wall_points_m.shape == (3, len(sim.scene.walls), 3)
    for k, (t, st, b, disp, force, wp) in enumerate(expected):
        fr = series.frame(k)
        assert fr["time_s"] == t and series.time_s[k] == t
        assert fr["displacement_mm"] == disp and fr["force_N"] == force
        assert np.allclose(fr["position"], st["position"], rtol=1e-6, atol=1e-9)
        assert np.allclose(fr["velocity"], st["velocity"], rtol=1e-5, atol=1e-9)
        assert np.array_equal(fr["region"], st["region"])
        assert np.array_equal(fr["bond_intact"], b.intact)
        assert series.intact_bonds[k] == np.count_nonzero(b.intact)
        # the failure ratio: stresses over their limits and, with separation failure on, the stretch
        expected = np.maximum(np.maximum(b.normal_ratio, np.abs(b.shear_ratio)), 0)
        if sim.scene.bond.break_on_separation:
            expected = np.maximum(expected, b.separation_ratio)
        assert np.allclose(fr["bond_ratio"], expected, rtol=1e-6, atol=1e-12)
        assert np.allclose(fr["wall_points_m"], wp) and np.allclose(series.wall_points_m[k], wp)


def test_view_rejects_a_bad_scene_like_run(tmp_path, capsys):
    from tdem.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(MINI_SCENE.read_text().replace("[simulation]", "[simulation]\nbogus_key = 1", 1)
                   if MINI_SCENE.exists() else "[simulation]\nbogus_key = 1\n")
    assert main(["view", str(bad), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdem: error: ") and "bogus_key" in err and len(err.strip().splitlines()) == 1
    assert main(["view", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2          # a folder without snapshots
    assert "no snapshots" in capsys.readouterr().err


# ----------------------------------------------------- the live viewer process


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ViewerProcess:
    def __init__(self, args, status_file: Path):
        self.status_file = status_file
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tdem", *args, "--status-file", str(status_file)],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True,   # its own process group, so nothing outlives the test
        )
        self.lines: list = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for_line(self, pattern: str, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None:
                time.sleep(0.2)   # let the reader catch the last lines
                break
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r}; output:\n{self.output}")

    def status(self) -> dict:
        try:
            return json.loads(self.status_file.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def wait_status(self, predicate, timeout_s: float, what: str) -> dict:
        deadline = time.monotonic() + timeout_s
        st = {}
        while time.monotonic() < deadline:
            st = self.status()
            if st and predicate(st):
                return st
            assert self.proc.poll() is None, f"viewer exited early:\n{self.output}"
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}; last status {st}; output:\n{self.output}")

    def kill(self):
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def live_viewer(tmp_path_factory):
    scene = _mini_scene_path()
    tmp = tmp_path_factory.mktemp("viewer")
    # Hold the requested port so the viewer has to move on to the next free one.
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    busy_port = blocker.getsockname()[1]
    viewer = ViewerProcess(["view", str(scene), "--host", "127.0.0.1", "--port", str(busy_port),
                            "--steps-per-frame", "20"], tmp / "status.json")
    try:
        m = viewer.wait_for_line(r"open (http://127\.0\.0\.1:(\d+))", timeout_s=240)
        viewer.url, viewer.port, viewer.busy_port = m.group(1), int(m.group(2)), busy_port
        yield viewer
    finally:
        blocker.close()
        viewer.kill()


def test_busy_port_moves_to_the_next_free_one(live_viewer):
    assert live_viewer.port != live_viewer.busy_port
    assert f"port {live_viewer.busy_port} was busy" in live_viewer.output
    st = live_viewer.wait_status(lambda s: "port" in s, 30, "the status file")
    assert st["port"] == live_viewer.port


def _hsv(img: np.ndarray) -> np.ndarray:
    from matplotlib.colors import rgb_to_hsv

    return rgb_to_hsv(img[..., :3].astype(float) / 255.0)


def _share_of_colour(hsv: np.ndarray, rgb) -> float:
    """Share of pixels with the hue of ``rgb`` and a clear saturation (any shading)."""
    target = _hsv(np.array([[rgb]], dtype=np.uint8))[0, 0]
    dh = np.abs(hsv[..., 0] - target[0])
    dh = np.minimum(dh, 1.0 - dh)
    mask = (dh < 0.035) & (hsv[..., 1] > 0.35 * target[1]) & (hsv[..., 2] > 0.2)
    return float(mask.mean())


@pytest.mark.browser
@pytest.mark.skipif(find_chromium() is None, reason="no Chromium; run .ci/install-browser.sh")
def test_live_view_in_a_real_browser(live_viewer, tmp_path):
    from PIL import Image

    import tdem
    from tdem.specimen import assemble

    viewer = live_viewer
    regions = sorted(set(np.unique(assemble(tdem.load_scene(_mini_scene_path())).region).tolist()))
    with HeadlessBrowser(width=1200, height=800) as browser:
        browser.goto(viewer.url + "/")
        viewer.wait_status(lambda s: s.get("clients", 0) >= 1, 90, "the browser to connect")
        assert re.search(r"client \d+ connected", viewer.wait_for_line(r"client \d+ connected", 10).group(0))
        # the force-displacement plot receives points while the simulation runs
        first = viewer.wait_status(lambda s: s.get("plot_points", 0) >= 2 and s.get("steps", 0) > 0, 120,
                                   "plot points")
        viewer.wait_status(lambda s: s["steps"] > first["steps"], 60, "the simulation to advance")
        deadline = time.monotonic() + 60
        while not browser.evaluate("document.querySelectorAll('.uplot canvas').length") and time.monotonic() < deadline:
            time.sleep(0.5)
        assert browser.evaluate("document.querySelectorAll('.uplot canvas').length") >= 1

        # Pause, pressed in the page: steps and displacement stop advancing.
        assert browser.click_button("Pause"), "no Pause button in the page"
        paused = viewer.wait_status(lambda s: s.get("playing") is False, 30, "the pause to arrive")
        time.sleep(1.0)
        a = viewer.status()
        time.sleep(1.5)
        b = viewer.status()
        assert a["steps"] == b["steps"] and a["displacement_mm"] == b["displacement_mm"], (a, b)
        assert b["steps"] >= paused["steps"]

        # Screenshot of the paused specimen: not blank, with the colour of every region it has.
        time.sleep(2.0)
        png = browser.screenshot_png()
        (tmp_path / "viewer.png").write_bytes(png)
        img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
        view = img[:, : int(img.shape[1] * 0.6)]          # left of the GUI panel
        hsv = _hsv(view)
        not_background = (hsv[..., 2] < 0.97) | (hsv[..., 1] > 0.08)
        assert not_background.mean() > 0.02, "the 3-D view looks blank"
        for code in regions:
            if code == 0:
                continue   # free spheres are grey, like the platens; nothing to tell apart
            share = _share_of_colour(hsv, colours.REGION_RGB[code])
            assert share > 0.002, f"{colours.REGION_NAMES[code]} colour not found in the screenshot ({share:.4f})"

        # Step, while paused, advances exactly one frame's worth of time steps (--steps-per-frame 20).
        assert browser.click_button("Step")
        stepped = viewer.wait_status(lambda s: s["steps"] != b["steps"], 30, "the single step")
        time.sleep(1.0)
        assert viewer.status()["steps"] == stepped["steps"] == b["steps"] + 20

        # Play again: the simulation moves on.
        assert browser.click_button("Play")
        going = viewer.wait_status(lambda s: s.get("playing") is True and s["steps"] > stepped["steps"], 60,
                                   "play to resume")

        # Reset rebuilds the scene in the simulation thread and starts again from step 0.
        assert browser.click_button("Reset")
        viewer.wait_status(lambda s: s.get("resets") == 1 and s["steps"] < going["steps"], 180, "the reset")
        viewer.wait_status(lambda s: s["steps"] > 0 and s.get("plot_points", 0) >= 1, 60, "the rebuilt run to play")


def test_ctrl_c_stops_the_viewer_cleanly(live_viewer):
    proc = live_viewer.proc
    assert proc.poll() is None, live_viewer.output
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=60) == 0, live_viewer.output
    time.sleep(0.3)
    assert "tdem view: stopped" in live_viewer.output
    assert "Traceback" not in live_viewer.output


def test_replay_of_a_run_folder(mini_sim, tmp_path):
    sim = mini_sim
    writer = SnapshotWriter(tmp_path / "run" / "snapshots", sim)
    for k in range(4):
        sim.step(5)
        writer.write(sim, displacement_mm=0.1 * k, force_N=2.0 * k)
    writer.close()
    viewer = ViewerProcess(["view", str(tmp_path / "run"), "--port", str(_free_port())], tmp_path / "status.json")
    try:
        viewer.wait_for_line(r"replaying 4 snapshots", 60)
        url = viewer.wait_for_line(r"open (http://\S+)", 60).group(1)
        # it plays by itself through to the last snapshot, the plot growing with it
        st = viewer.wait_status(lambda s: s.get("snapshot") == 3, 60, "the replay to reach the end")
        assert st["mode"] == "replay" and st["n_snapshots"] == 4 and st["plot_points"] == 4
        assert st["force_N"] == 6.0 and st["displacement_mm"] == pytest.approx(0.3)
        assert st["time_s"] == pytest.approx(sim.time_s)
        if find_chromium() is not None:
            with HeadlessBrowser(width=1000, height=700) as browser:
                browser.goto(url + "/")
                viewer.wait_status(lambda s: s.get("clients", 0) >= 1, 90, "the browser to connect")
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline and not browser.evaluate(
                        "document.body.innerText.includes('Snapshot')"):
                    time.sleep(0.3)
                assert browser.evaluate("document.body.innerText.includes('Snapshot')"), "no time slider"
                assert browser.click_button("First snapshot")
                viewer.wait_status(lambda s: s.get("snapshot") == 0, 30, "the jump to the first snapshot")
        os.killpg(viewer.proc.pid, signal.SIGINT)
        assert viewer.proc.wait(timeout=30) == 0, viewer.output
    finally:
        viewer.kill()


def test_scene_view_filters_bonds_and_flashes_the_broken_ones_once():
    import viser

    from tdem.viewer.app import MM_PER_M, Frame, SceneView

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        walls = WallGeometry(["floor", "platen"], np.array([[0, 0, 1.0], [0, 0, -1.0]]),
                             np.full((2, 2), 0.01), ["", "loading"])
        pos = np.array([[0, 0, 0], [1e-3, 0, 0], [2e-3, 0, 0], [3e-3, 0, 0]], float)
        bi, bj = np.array([0, 1, 2]), np.array([1, 2, 3])

        def frame(intact, ratio, wall_z=4e-3):
            return Frame(pos, np.full(4, 5e-4), np.array([1, 1, 2, 2]), np.zeros((4, 3)),
                         np.array([[0, 0, 0], [0, 0, wall_z]], float), 0.0, 0.0, 0.0, 0,
                         np.array(intact), np.array(ratio, float))

        first = frame([True, True, True], [0.1, 0.6, 0.9])
        view = SceneView(server, walls, bi, bj, first)
        ctl = dict(colour_mode="region", speed_scale_m_per_s=0.1, sphere_scale=0.5, show_bonds=True,
                   bond_threshold=0.5, flash_broken=True)
        assert view.draw_bonds(first, ctl) == 2                       # ratios 0.6 and 0.9
        segs = view._bond_handle.points
        assert np.allclose(segs[:, 0], pos[[1, 2]] * MM_PER_M) and np.allclose(segs[:, 1], pos[[2, 3]] * MM_PER_M)
        assert np.array_equal(view._bond_handle.colors[:, 0], colours.bond_ratio_rgb([0.6, 0.9]))
        # bond 2 breaks: drawn once in the flash colour, then gone
        broke = frame([True, True, False], [0.1, 0.6, 0.9])
        assert view.draw_bonds(broke, ctl) == 2
        assert np.array_equal(view._bond_handle.colors[1, 0], colours.FLASH_RGB)
        assert view.draw_bonds(broke, ctl) == 1
        assert np.allclose(view._bond_handle.points[0, 0], pos[1] * MM_PER_M)
        # spheres: own radii times the size factor, region colours; the platen follows its wall
        view.draw_particles(frame([True] * 3, [0] * 3, wall_z=3e-3), ctl)
        assert np.allclose(view._particles.batched_scales, 0.5 * 5e-4 * MM_PER_M)
        assert np.array_equal(view._particles.batched_colors, colours.region_rgb([1, 1, 2, 2]))
        from tdem.viewer.app import PLATEN_THICKNESS_MM

        assert np.allclose(view._platens[1].position, [0, 0, 3.0 + 0.5 * PLATEN_THICKNESS_MM])
        # very large scenes (or --points): a point cloud instead of meshes
        points = SceneView(server, walls, bi, bj, first, use_points=True)
        points.draw_particles(first, dict(ctl, colour_mode="speed"))
        assert points._particles.points.shape == (4, 3)
        assert np.array_equal(points._particles.colors, colours.speed_rgb(np.zeros(4), 0.1))
    finally:
        server.stop()
