"""The browser viewer: a viser server fed by one producer thread.

Threads: viser runs its own event loop thread and calls GUI callbacks from a
thread pool. Those callbacks only write into :class:`Controls` (plain values
behind a lock). One producer thread owns everything else: it builds the
``Simulation`` (so Taichi is initialised, stepped and read out by that thread
only), steps it, and pushes scene and GUI updates to viser. Replay uses the
same structure with snapshots instead of a simulation.

The scene is drawn in millimetres (positions x 1000): particle radii of a
fraction of a millimetre would otherwise sit below the browser camera's
near-plane defaults.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from tdem import io as tio
from tdem.viewer import colours
from tdem.output.geometry import quat_z_to
from tdem.output.snapshots import SnapshotSeries, ratio_of

MM_PER_M = 1e3
# Above this many spheres, instanced meshes get slow in the browser: points instead.
POINT_CLOUD_THRESHOLD = 200_000
PLOT_MAX_POINTS = 4000
PLOT_PERIOD_S = 0.2
STATUS_PERIOD_S = 0.25
MAX_FPS = 30.0
# With automatic steps per frame, the simulation gets what is left of this frame
# time after drawing: the picture stays above 10 updates a second on any scene.
AUTO_TARGET_FPS = 15.0
PLATEN_THICKNESS_MM = 0.5


# --------------------------------------------------------------------------- data


@dataclass
class WallGeometry:
    names: list
    normals: np.ndarray          # (n, 3) unit, into the domain
    sizes_m: np.ndarray          # (n, 2)
    roles: list

    @classmethod
    def from_scene_walls(cls, walls) -> "WallGeometry":
        walls = list(walls)
        return cls(
            names=[w.name for w in walls],
            normals=_unit_rows(np.array([w.normal for w in walls], dtype=float).reshape(-1, 3)),
            sizes_m=np.array([w.size_m for w in walls], dtype=float).reshape(-1, 2),
            roles=[w.role or "" for w in walls],
        )

    @property
    def loading_index(self) -> Optional[int]:
        for k, role in enumerate(self.roles):
            if role == "loading":
                return k
        return None


@dataclass
class Frame:
    """What one picture needs; bonds are None when they were not refreshed this frame."""

    position_m: np.ndarray
    radius_m: np.ndarray
    region: np.ndarray
    velocity_m_per_s: np.ndarray
    wall_points_m: np.ndarray
    time_s: float
    displacement_mm: float
    force_N: float
    steps: Optional[int] = None
    bond_intact: Optional[np.ndarray] = None
    bond_ratio: Optional[np.ndarray] = None
    bond_i: Optional[np.ndarray] = None   # live runs: the bond list can grow (formation_time > 0)
    bond_j: Optional[np.ndarray] = None


def _unit_rows(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def loading_force_N(wall_forces_N: np.ndarray, walls: WallGeometry) -> float:
    """Compressive force on the loading platen: the particles push it against its normal."""
    k = walls.loading_index
    if k is None:
        return 0.0
    return float(-np.dot(np.asarray(wall_forces_N, dtype=float)[k], walls.normals[k]))


def frame_from_sim(sim, walls: WallGeometry, with_bonds: bool) -> Frame:
    st = sim.state()
    frame = Frame(
        position_m=np.asarray(st["position"]),
        radius_m=np.asarray(st["radius"]),
        region=np.asarray(st["region"]),
        velocity_m_per_s=np.asarray(st["velocity"]),
        wall_points_m=np.asarray(sim.wall_points_m(), dtype=float).reshape(-1, 3),
        time_s=float(sim.time_s),
        displacement_mm=MM_PER_M * float(sim.loading_displacement_m()),
        force_N=(float(sim.loading_force_N()) if hasattr(sim, "loading_force_N")
                 else loading_force_N(sim.wall_forces_N(), walls)),
        steps=int(sim.steps),
    )
    if with_bonds:
        b = sim.bonds()
        frame.bond_intact = np.asarray(b.intact, dtype=bool)
        frame.bond_ratio = ratio_of(b)
        frame.bond_i, frame.bond_j = np.asarray(b.i), np.asarray(b.j)
    return frame


def frame_from_snapshot(snap: dict) -> Frame:
    return Frame(
        position_m=snap["position"],
        radius_m=snap["radius"],
        region=snap["region"],
        velocity_m_per_s=snap["velocity"],
        wall_points_m=np.asarray(snap["wall_points_m"], dtype=float).reshape(-1, 3),
        time_s=snap["time_s"],
        displacement_mm=snap["displacement_mm"],
        force_N=snap["force_N"],
        bond_intact=np.asarray(snap["bond_intact"], dtype=bool),
        bond_ratio=np.asarray(snap["bond_ratio"], dtype=float),
    )


# ----------------------------------------------------------------------- controls


@dataclass
class Controls:
    """Values the GUI callbacks write and the producer thread reads."""

    playing: bool = True
    step_requests: int = 0
    reset_requested: bool = False
    steps_per_frame: int = 50
    auto_steps: bool = True              # choose steps_per_frame to hold AUTO_TARGET_FPS
    colour_mode: str = "region"          # "region" | "speed"
    speed_scale_m_per_s: float = 0.1
    sphere_scale: float = 1.0
    show_bonds: bool = True
    bond_threshold: float = 0.0
    flash_broken: bool = True
    replay_index: Optional[int] = None   # replay: a snapshot the user picked
    replay_fps: float = 5.0
    display_dirty: bool = True           # redraw even when paused
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def set(self, **values) -> None:
        with self.lock:
            for k, v in values.items():
                setattr(self, k, v)
            self.display_dirty = True

    def take(self) -> dict:
        """A consistent copy of all values; consumes one-shot requests."""
        with self.lock:
            out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "lock"}
            self.step_requests = 0
            self.reset_requested = False
            self.replay_index = None
            self.display_dirty = False
        return out


# ------------------------------------------------------------------------ drawing


def _unit_sphere(subdivisions: int = 1):
    import trimesh  # a viser dependency

    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(ico.vertices, dtype=np.float32), np.asarray(ico.faces, dtype=np.uint32)


class SceneView:
    """Scene nodes for particles, bonds and platens. Only the producer thread calls it."""

    def __init__(self, server, walls: WallGeometry, bond_i, bond_j, first: Frame,
                 use_points: bool = False):
        self.server = server
        self.walls = walls
        self.bond_i = np.asarray(bond_i, dtype=np.int64)
        self.bond_j = np.asarray(bond_j, dtype=np.int64)
        self.n = len(first.radius_m)
        self.use_points = use_points or self.n > POINT_CLOUD_THRESHOLD
        self._prev_intact: Optional[np.ndarray] = None
        self._bond_handle = None
        self._bonds_shown = 0
        # Image-based lighting and shadow maps cost more than the spheres themselves
        # in a software renderer and add little to this view: plain lights only.
        server.scene.configure_environment_map(None)
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        # Soft fill from all sides, so the far sides of the spheres are not black.
        server.scene.add_light_hemisphere("/fill_light", sky_color=(255, 255, 255),
                                          ground_color=(150, 150, 150), intensity=1.2)
        pos_mm = (first.position_m * MM_PER_M).astype(np.float32)
        rad_mm = (first.radius_m * MM_PER_M).astype(np.float32)
        rgb = colours.region_rgb(first.region)
        if self.use_points:
            size = float(2.0 * np.median(rad_mm)) if self.n else 0.1
            self._particles = server.scene.add_point_cloud(
                "/particles", points=pos_mm, colors=rgb, point_size=size, point_shape="circle",
            )
        else:
            verts, faces = _unit_sphere(1 if self.n > 20_000 else 2)
            self._particles = server.scene.add_batched_meshes_simple(
                "/particles", verts, faces,
                batched_wxyzs=np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (self.n, 1)),
                batched_positions=pos_mm,
                batched_scales=rad_mm,
                batched_colors=rgb,
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
        self._platens = []
        for k, name in enumerate(walls.names):
            a, b = (walls.sizes_m[k] * MM_PER_M).tolist()
            handle = server.scene.add_box(
                f"/platens/{name}", color=colours.PLATEN_RGB,
                dimensions=(a, b, PLATEN_THICKNESS_MM),
                wxyz=quat_z_to(walls.normals[k]),
                position=self._platen_centre_mm(first.wall_points_m, k),
                opacity=0.35, cast_shadow=False, receive_shadow=False,
            )
            self._platens.append(handle)

    def _platen_centre_mm(self, wall_points_m: np.ndarray, k: int) -> tuple:
        if k >= len(wall_points_m):
            return (0.0, 0.0, 0.0)
        # The box sits behind the contact plane so its face is the wall.
        c = wall_points_m[k] * MM_PER_M - self.walls.normals[k] * (0.5 * PLATEN_THICKNESS_MM)
        return tuple(float(x) for x in c)

    def particle_colours(self, frame: Frame, ctl: dict) -> np.ndarray:
        if ctl["colour_mode"] == "speed":
            speed = np.linalg.norm(frame.velocity_m_per_s, axis=1)
            return colours.speed_rgb(speed, ctl["speed_scale_m_per_s"])
        return colours.region_rgb(frame.region)

    def draw_particles(self, frame: Frame, ctl: dict) -> None:
        pos_mm = (frame.position_m * MM_PER_M).astype(np.float32)
        rgb = self.particle_colours(frame, ctl)
        h = self._particles
        if self.use_points:
            h.points = pos_mm
            h.colors = rgb
        else:
            h.batched_positions = pos_mm
            h.batched_scales = (frame.radius_m * (MM_PER_M * ctl["sphere_scale"])).astype(np.float32)
            h.batched_colors = rgb
        for k, handle in enumerate(self._platens):
            handle.position = self._platen_centre_mm(frame.wall_points_m, k)

    def draw_bonds(self, frame: Frame, ctl: dict) -> int:
        """Redraw the bond segments; returns how many are shown."""
        if frame.bond_i is not None and len(frame.bond_i) != len(self.bond_i):
            self.bond_i = np.asarray(frame.bond_i, dtype=np.int64)
            self.bond_j = np.asarray(frame.bond_j, dtype=np.int64)
            self._prev_intact = None
        if frame.bond_intact is None or len(self.bond_i) == 0:
            if self._bond_handle is not None and len(self.bond_i) == 0:
                self._bond_handle.visible = False
            return self._bonds_shown
        intact = frame.bond_intact
        newly_broken = (
            self._prev_intact & ~intact
            if self._prev_intact is not None and len(self._prev_intact) == len(intact)
            else np.zeros_like(intact)
        )
        self._prev_intact = intact.copy()
        if not ctl["show_bonds"]:
            if self._bond_handle is not None:
                self._bond_handle.visible = False
            self._bonds_shown = 0
            return 0
        ratio = np.nan_to_num(frame.bond_ratio, nan=0.0)
        shown = intact & (ratio >= ctl["bond_threshold"])
        flash = newly_broken if ctl["flash_broken"] else np.zeros_like(intact)
        idx = np.flatnonzero(shown | flash)
        pos_mm = (frame.position_m * MM_PER_M).astype(np.float32)
        segs = np.empty((len(idx), 2, 3), dtype=np.float32)
        segs[:, 0] = pos_mm[self.bond_i[idx]]
        segs[:, 1] = pos_mm[self.bond_j[idx]]
        rgb = colours.bond_ratio_rgb(ratio[idx])
        rgb[flash[idx]] = colours.FLASH_RGB
        cols = np.repeat(rgb[:, None, :], 2, axis=1)
        if len(idx) == 0:
            if self._bond_handle is not None:
                self._bond_handle.visible = False
        elif self._bond_handle is None:
            self._bond_handle = self.server.scene.add_line_segments(
                "/bonds", points=segs, colors=cols, thickness=3.0, thickness_units="screen",
            )
        else:
            with self.server.atomic():
                self._bond_handle.points = segs
                self._bond_handle.colors = cols
                self._bond_handle.visible = True
        self._bonds_shown = int(len(idx))
        return self._bonds_shown

    def reset_bond_memory(self) -> None:
        self._prev_intact = None


def view_camera(server, frame: Frame, walls: WallGeometry, axis: Optional[np.ndarray] = None) -> None:
    """Point the initial camera at the specimen: up against the loading direction,
    looking obliquely along the stalk axis so the cross-section is in view."""
    if len(frame.position_m) == 0:
        return
    pos_mm = frame.position_m * MM_PER_M
    lo, hi = pos_mm.min(axis=0), pos_mm.max(axis=0)
    centre = 0.5 * (lo + hi)
    extent = float(np.max(hi - lo)) or 1.0
    k = walls.loading_index
    up = -walls.normals[k] if k is not None else np.array([0.0, 0.0, 1.0])
    if axis is None:
        # The stalk axis: the longest box side perpendicular to the load.
        span = (hi - lo) * (1.0 - np.abs(up))
        axis = np.eye(3)[int(np.argmax(span))]
    axis = np.asarray(axis, dtype=float)
    side = np.cross(up, axis)
    # Nearly level with the specimen, so the view passes between the platens.
    direction = 0.85 * axis + 0.5 * side + 0.15 * up
    direction /= np.linalg.norm(direction)
    server.scene.set_up_direction(tuple(float(x) for x in up))
    cam = server.initial_camera
    cam.look_at = tuple(float(x) for x in centre)
    cam.position = tuple(float(x) for x in centre + 2.0 * extent * direction)
    cam.up = tuple(float(x) for x in up)


# ---------------------------------------------------------------------- GUI panel


class Panel:
    """The GUI controls and readouts. Callbacks only touch ``Controls``."""

    def __init__(self, server, ctl: Controls, *, replay_len: Optional[int] = None,
                 speed_scale_m_per_s: float = 0.1, max_steps_per_frame: int = 5000):
        gui = server.gui
        self.server = server
        self.ctl = ctl
        gui.configure_theme(control_width="large", show_share_button=False)
        with gui.add_folder("Run"):
            self.play = gui.add_button("Pause" if ctl.playing else "Play", icon=None)
            self.step = gui.add_button("Step" if replay_len is None else "Next snapshot")
            self.reset = gui.add_button("Reset" if replay_len is None else "First snapshot")
            if replay_len is None:
                self.steps_per_frame = gui.add_slider(
                    "Steps per frame", min=1, max=max_steps_per_frame, step=1,
                    initial_value=int(min(ctl.steps_per_frame, max_steps_per_frame)),
                    hint="time steps between two pictures; Step advances this many",
                )
                self.slider = None
            else:
                self.steps_per_frame = None
                self.slider = gui.add_slider("Snapshot", min=0, max=max(replay_len - 1, 1), step=1,
                                             initial_value=0, disabled=replay_len < 2)
                self.fps = gui.add_slider("Snapshots per second", min=1, max=30, step=1,
                                          initial_value=int(ctl.replay_fps))
            if replay_len is None:
                self.auto_steps = gui.add_checkbox(
                    "Auto steps per frame", ctl.auto_steps,
                    hint=f"choose steps per frame to keep about {AUTO_TARGET_FPS:.0f} pictures a second")
            else:
                self.auto_steps = None
            self.time_text = gui.add_markdown("t = 0 s")
            self.disp = gui.add_number("Displacement (mm)", 0.0, disabled=True, step=1e-4)
            self.force = gui.add_number("Force (N)", 0.0, disabled=True, step=1e-3)
            self.broken = gui.add_number("Broken bonds", 0, disabled=True, step=1)
        with gui.add_folder("Force-displacement"):
            from viser import uplot

            self.plot = gui.add_uplot(
                data=(np.zeros(1), np.zeros(1), np.zeros(1)),
                series=(
                    uplot.Series(label="displacement (mm)"),
                    uplot.Series(label="force (N)", stroke="#c0392b", width=2, scale="N"),
                    uplot.Series(label="intact bonds", stroke="#2471a3", width=1.5, scale="bonds"),
                ),
                scales={"x": uplot.Scale(time=False, auto=True),
                        "N": uplot.Scale(auto=True), "bonds": uplot.Scale(auto=True)},
                axes=(
                    uplot.Axis(label="displacement (mm)"),
                    uplot.Axis(scale="N", label="force (N)"),
                    uplot.Axis(scale="bonds", side=1, label="intact bonds", grid={"show": False}),
                ),
                aspect=1.4,
            )
        with gui.add_folder("Display"):
            self.colour = gui.add_dropdown("Colour", ("region", "speed"), initial_value=ctl.colour_mode)
            self.speed_top = gui.add_number("Speed scale (mm/s)", float(1e3 * speed_scale_m_per_s),
                                            min=1e-6, step=0.01)
            self.sphere_scale = gui.add_slider("Sphere size", min=0.1, max=1.0, step=0.05,
                                               initial_value=ctl.sphere_scale,
                                               hint="shrink spheres to see the bonds between them")
            self.legend = gui.add_html(
                colours.speed_legend_html(ctl.speed_scale_m_per_s) if ctl.colour_mode == "speed"
                else colours.region_legend_html())
            self.show_bonds = gui.add_checkbox("Show bonds", ctl.show_bonds)
            self.threshold = gui.add_slider("Bonds above ratio", min=0.0, max=1.0, step=0.01,
                                            initial_value=ctl.bond_threshold,
                                            hint="show only bonds with max(sigma/sigma_c, tau/tau_c) at least this")
            self.flash = gui.add_checkbox("Flash broken bonds", ctl.flash_broken)
            gui.add_html(colours.bond_legend_html())
        self.message = gui.add_markdown("")
        self._wire()

    def _wire(self) -> None:
        ctl = self.ctl

        @self.play.on_click
        def _(_):
            with ctl.lock:
                ctl.playing = not ctl.playing
                playing = ctl.playing
            self.play.label = "Pause" if playing else "Play"

        @self.step.on_click
        def _(_):
            with ctl.lock:
                ctl.playing = False
                ctl.step_requests += 1
            self.play.label = "Play"

        @self.reset.on_click
        def _(_):
            ctl.set(reset_requested=True)

        if self.steps_per_frame is not None:
            @self.steps_per_frame.on_update
            def _(event):
                if event.client is None:
                    return   # the producer showing its automatic choice
                ctl.set(steps_per_frame=int(self.steps_per_frame.value), auto_steps=False)
                self.auto_steps.value = False

            @self.auto_steps.on_update
            def _(_):
                ctl.set(auto_steps=bool(self.auto_steps.value))
        if self.slider is not None:
            @self.slider.on_update
            def _(event):
                if event.client is None:
                    return   # the producer following the replay
                ctl.set(replay_index=int(self.slider.value))

            @self.fps.on_update
            def _(_):
                ctl.set(replay_fps=float(self.fps.value))

        @self.colour.on_update
        def _(_):
            ctl.set(colour_mode=self.colour.value)
            self.legend.content = (
                colours.speed_legend_html(ctl.speed_scale_m_per_s)
                if self.colour.value == "speed" else colours.region_legend_html()
            )

        @self.speed_top.on_update
        def _(_):
            top = max(float(self.speed_top.value), 1e-6) * 1e-3
            ctl.set(speed_scale_m_per_s=top)
            if ctl.colour_mode == "speed":
                self.legend.content = colours.speed_legend_html(top)

        @self.sphere_scale.on_update
        def _(_):
            ctl.set(sphere_scale=float(self.sphere_scale.value))

        @self.show_bonds.on_update
        def _(_):
            ctl.set(show_bonds=bool(self.show_bonds.value))

        @self.threshold.on_update
        def _(_):
            ctl.set(bond_threshold=float(self.threshold.value))

        @self.flash.on_update
        def _(_):
            ctl.set(flash_broken=bool(self.flash.value))

    def set_playing_label(self, playing: bool) -> None:
        self.play.label = "Pause" if playing else "Play"

    def show_readouts(self, frame: Frame, broken: int, extra: str = "") -> None:
        self.disp.value = round(float(frame.displacement_mm), 6)
        self.force.value = round(float(frame.force_N), 4)
        self.broken.value = int(broken)
        steps = f", step {frame.steps}" if frame.steps is not None else ""
        self.time_text.content = f"t = {frame.time_s:.6g} s{steps}{extra}"


class CurveHistory:
    """Force-displacement points for the plot, thinned to a bounded size."""

    def __init__(self):
        self.clear()

    def clear(self) -> None:
        self.x_mm: list = []
        self.force_N: list = []
        self.intact: list = []

    def add(self, x_mm: float, force_N: float, intact: int) -> None:
        if self.x_mm and x_mm == self.x_mm[-1] and force_N == self.force_N[-1] and intact == self.intact[-1]:
            return
        self.x_mm.append(float(x_mm))
        self.force_N.append(float(force_N))
        self.intact.append(float(intact))
        if len(self.x_mm) > PLOT_MAX_POINTS:
            # Keep every other old point and the newest, so the plot's cost stays bounded.
            for name in ("x_mm", "force_N", "intact"):
                seq = getattr(self, name)
                setattr(self, name, seq[:-1:2] + seq[-1:])

    def arrays(self):
        if not self.x_mm:
            return (np.zeros(1), np.zeros(1), np.zeros(1))
        return (np.array(self.x_mm), np.array(self.force_N), np.array(self.intact))

    def __len__(self) -> int:
        return len(self.x_mm)


# -------------------------------------------------------------------- producers


class _Producer(threading.Thread):
    """Common loop plumbing: stop flag, status file, frame pacing."""

    def __init__(self, server, ctl: Controls, status_file: Optional[Path], max_fps: float):
        super().__init__(name="tdem-view-producer", daemon=True)
        self.server = server
        self.ctl = ctl
        self.status_file = Path(status_file) if status_file else None
        self.min_frame_s = 1.0 / max_fps if max_fps > 0 else 0.0
        self.stop_event = threading.Event()
        self.ready = threading.Event()
        self.error: Optional[BaseException] = None
        self.frames_drawn = 0
        self.bond_updates = 0
        self.fps = 0.0
        self._last_status = 0.0
        self._status: dict = {}

    def write_status(self, force: bool = False, **values) -> None:
        self._status.update(values)
        now = time.monotonic()
        if not self.status_file or (not force and now - self._last_status < STATUS_PERIOD_S):
            return
        self._last_status = now
        self._status.update(
            clients=len(self.server.get_clients()) if self.server is not None else 0,
            frames_drawn=self.frames_drawn,
            bond_updates=self.bond_updates,
            fps=round(self.fps, 2),
            pid=os.getpid(),
        )
        try:
            tio.write_json(self.status_file, self._status)
        except OSError:
            pass


class LiveProducer(_Producer):
    """Owns the Simulation: builds it, steps it, draws it."""

    def __init__(self, scene, make_simulation: Callable, ctl: Controls, *, status_file=None,
                 max_fps: float = MAX_FPS, use_points: bool = False):
        super().__init__(None, ctl, status_file, max_fps)
        self.scene = scene
        self.make_simulation = make_simulation
        self.use_points = use_points
        self.sim = None
        self.walls = WallGeometry.from_scene_walls(getattr(scene, "walls", ()))
        self.history = CurveHistory()
        self.n_bonds = 0
        self.broken = 0
        self.intact = 0
        self.attach = threading.Event()
        self.resets = 0
        self.view: Optional[SceneView] = None
        self.panel: Optional[Panel] = None

    def build(self):
        self.sim = self.make_simulation(self.scene)

    def run(self) -> None:
        try:
            self.build()
        except BaseException as err:   # handed to the main thread, which reports it
            self.error = err
            self.ready.set()
            return
        self.ready.set()
        # The main thread starts the server once the build worked, then lets us draw.
        while not self.attach.wait(0.1):
            if self.stop_event.is_set():
                return
        try:
            self._loop()
        except BaseException as err:
            self.error = err
            print(f"tdem view: simulation stopped: {err}", file=sys.stderr, flush=True)
            if self.panel is not None:
                try:
                    self.panel.message.content = f"**Simulation stopped:** {err}"
                except Exception:
                    pass
            self.write_status(force=True, error=str(err))
            # Keep serving the last picture until the user stops the viewer.
            self.stop_event.wait()

    def setup_scene(self, server, panel: Panel) -> None:
        """Called by the producer thread itself, once the server exists."""
        self.server = server
        self.panel = panel

    def _first_frame(self) -> Frame:
        frame = frame_from_sim(self.sim, self.walls, with_bonds=True)
        self.bond_i, self.bond_j = frame.bond_i, frame.bond_j
        self.n_bonds = len(self.bond_i)
        return frame

    def _loop(self) -> None:
        frame = self._first_frame()
        axis = _stalk_axis(self.scene)
        view_camera(self.server, frame, self.walls, axis)
        self.view = SceneView(self.server, self.walls, self.bond_i, self.bond_j, frame, self.use_points)
        ctl = self.ctl.take()
        self._draw(frame, ctl, bonds=True)
        self.history.add(frame.displacement_mm, frame.force_N, self.intact)
        last_plot = 0.0
        last_bonds = time.monotonic()
        bond_cost_s = 0.0
        frame_clock = time.monotonic()
        step_cost_s = None      # seconds per time step, smoothed
        draw_cost_s = 0.0       # seconds to read out and send one frame, smoothed
        auto_n = int(self.ctl.steps_per_frame)
        last_auto_shown = 0.0
        while not self.stop_event.is_set():
            t0 = time.monotonic()
            ctl = self.ctl.take()
            if ctl["reset_requested"]:
                self._reset()
                frame = self._first_frame()
                self.view.reset_bond_memory()
                self._draw(frame, ctl, bonds=True)
                self.history.add(frame.displacement_mm, frame.force_N, self.intact)
                last_plot = 0.0
                continue
            n = 0
            if self.sim.finished:
                if ctl["playing"]:
                    self.ctl.set(playing=False)
                    self.panel.set_playing_label(False)
                    self.panel.message.content = ("Run finished (the platen reached its stop or the scene's "
                                                  "duration ended). Reset to run again.")
            elif ctl["playing"] or ctl["step_requests"]:
                n = auto_n if ctl["auto_steps"] else int(ctl["steps_per_frame"])
            if n == 0 and not ctl["display_dirty"]:
                self.write_status(**self._status_values(frame))
                time.sleep(0.03)
                continue
            if n:
                ts = time.monotonic()
                self.sim.step(n)
                c = (time.monotonic() - ts) / n
                step_cost_s = c if step_cost_s is None else 0.7 * step_cost_s + 0.3 * c
            td = time.monotonic()
            # Bonds cost more to send than spheres; refresh them less often when they are slow.
            bond_period = min(1.0, 4.0 * bond_cost_s)
            want_bonds = (not n) or ctl["display_dirty"] or (t0 - last_bonds >= bond_period)
            frame = frame_from_sim(self.sim, self.walls, with_bonds=want_bonds)
            tb = self._draw(frame, ctl, bonds=want_bonds)
            if want_bonds:
                bond_cost_s = tb
                last_bonds = t0
            if n:
                self.history.add(frame.displacement_mm, frame.force_N, self.intact)
            draw_cost_s = 0.7 * draw_cost_s + 0.3 * (time.monotonic() - td)
            if step_cost_s:
                budget = max(0.02, 1.0 / AUTO_TARGET_FPS - draw_cost_s)
                want = int(np.clip(budget / step_cost_s, 1, 5000))
                auto_n = int(np.clip(want, auto_n // 2, 2 * auto_n + 1))   # no sudden jumps
            now = time.monotonic()
            if ctl["auto_steps"] and now - last_auto_shown > 0.5:
                self.panel.steps_per_frame.value = int(auto_n)
                with self.ctl.lock:
                    self.ctl.steps_per_frame = int(auto_n)
                last_auto_shown = now
            if now - last_plot >= PLOT_PERIOD_S:
                self.panel.plot.data = self.history.arrays()
                last_plot = now
            dt = now - frame_clock
            frame_clock = now
            self.fps = 0.8 * self.fps + 0.2 * (1.0 / dt if dt > 0 else 0.0)
            self.write_status(**self._status_values(frame))
            spare = self.min_frame_s - (time.monotonic() - t0)
            if spare > 0:
                time.sleep(spare)

    def _status_values(self, frame: Frame) -> dict:
        return dict(
            mode="live",
            playing=bool(self.ctl.playing),
            steps=frame.steps,
            time_s=frame.time_s,
            displacement_mm=frame.displacement_mm,
            force_N=frame.force_N,
            n_particles=int(len(frame.radius_m)),
            n_bonds=self.n_bonds,
            intact_bonds=self.intact,
            broken_bonds=self.broken,
            plot_points=len(self.history),
            finished=bool(self.sim.finished) if self.sim is not None else False,
            resets=self.resets,
            steps_per_frame=int(self.ctl.steps_per_frame),
            auto_steps=bool(self.ctl.auto_steps),
        )

    def _draw(self, frame: Frame, ctl: dict, bonds: bool) -> float:
        """Draw a frame; returns the seconds spent on bonds."""
        self.view.draw_particles(frame, ctl)
        tb = 0.0
        if bonds and frame.bond_intact is not None:
            t = time.monotonic()
            self.n_bonds = len(frame.bond_intact)
            self.intact = int(np.count_nonzero(frame.bond_intact))
            self.broken = self.n_bonds - self.intact
            self.view.draw_bonds(frame, ctl)
            tb = time.monotonic() - t
            self.bond_updates += 1
        self.panel.show_readouts(frame, self.broken, extra=f", {self.fps:.0f} frames/s")
        self.frames_drawn += 1
        return tb

    def _reset(self) -> None:
        self.panel.message.content = "Rebuilding the scene..."
        old = self.sim
        self.sim = None
        del old
        self.sim = self.make_simulation(self.scene)
        self.resets += 1
        self.history.clear()
        self.panel.message.content = ""


class ReplayProducer(_Producer):
    """Plays a run's snapshots; no Taichi involved."""

    def __init__(self, series: SnapshotSeries, ctl: Controls, *, status_file=None,
                 max_fps: float = MAX_FPS, use_points: bool = False):
        super().__init__(None, ctl, status_file, max_fps)
        self.series = series
        self.use_points = use_points
        self.walls = WallGeometry(
            names=list(series.wall_names), normals=_unit_rows(series.wall_normals),
            sizes_m=series.wall_sizes_m, roles=list(series.wall_roles),
        )
        self.panel: Optional[Panel] = None
        self.attach = threading.Event()
        self.index = 0
        self.ready.set()

    def setup_scene(self, server, panel: Panel) -> None:
        self.server = server
        self.panel = panel

    def run(self) -> None:
        while not self.attach.wait(0.1):
            if self.stop_event.is_set():
                return
        try:
            self._loop()
        except BaseException as err:
            self.error = err
            print(f"tdem view: replay stopped: {err}", file=sys.stderr, flush=True)
            self.write_status(force=True, error=str(err))
            self.stop_event.wait()

    def _loop(self) -> None:
        s = self.series
        frame = frame_from_snapshot(s.frame(0))
        view_camera(self.server, frame, self.walls)
        view = SceneView(self.server, self.walls, s.bond_i, s.bond_j, frame, self.use_points)
        n_bonds = len(s.bond_i)
        last_advance = time.monotonic()
        shown = -1
        was_playing = False
        while not self.stop_event.is_set():
            ctl = self.ctl.take()
            idx = self.index
            if ctl["playing"] and not was_playing and idx == len(s) - 1:
                idx = 0   # Play at the end starts the replay again
            was_playing = ctl["playing"]
            if ctl["reset_requested"]:
                idx = 0
                view.reset_bond_memory()
            if ctl["replay_index"] is not None:
                idx = int(ctl["replay_index"])
            if ctl["step_requests"]:
                idx = min(idx + ctl["step_requests"], len(s) - 1)
            now = time.monotonic()
            if ctl["playing"] and now - last_advance >= 1.0 / max(ctl["replay_fps"], 0.1):
                if idx < len(s) - 1:
                    idx += 1
                else:
                    self.ctl.set(playing=False)
                    self.panel.set_playing_label(False)
                last_advance = now
            idx = int(np.clip(idx, 0, len(s) - 1))
            if idx != shown or ctl["display_dirty"]:
                if idx != shown:
                    frame = frame_from_snapshot(s.frame(idx))
                view.draw_particles(frame, ctl)
                view.draw_bonds(frame, ctl)
                intact = int(np.count_nonzero(frame.bond_intact))
                self.panel.show_readouts(frame, n_bonds - intact, extra=f", snapshot {idx + 1}/{len(s)}")
                if self.panel.slider is not None and int(self.panel.slider.value) != idx:
                    self.panel.slider.value = idx
                # The curve up to the shown snapshot: the plot grows as the replay plays.
                k = idx + 1
                self.panel.plot.data = (
                    s.displacement_mm[:k].astype(float), s.force_N[:k].astype(float),
                    s.intact_bonds[:k],
                )
                shown = idx
                self.frames_drawn += 1
            self.index = idx
            self.write_status(
                mode="replay", playing=bool(self.ctl.playing), snapshot=idx, n_snapshots=len(s),
                time_s=frame.time_s, displacement_mm=frame.displacement_mm, force_N=frame.force_N,
                broken_bonds=n_bonds - int(np.count_nonzero(frame.bond_intact)), plot_points=idx + 1,
            )
            time.sleep(0.02)


def _stalk_axis(scene) -> Optional[np.ndarray]:
    for body in getattr(scene, "bodies", ()):
        if getattr(body, "kind", None) == "stalk":
            return np.eye(3)["xyz".index(body.axis)]
    return None


def default_speed_scale(scene) -> float:
    """Top of the speed colour scale: twice the loading platen's speed (particles
    next to it move about as fast), or 0.1 m/s without a moving platen."""
    w = scene.loading_wall if scene is not None else None
    v = float(np.linalg.norm(w.velocity_m_per_s)) if w is not None else 0.0
    return 2.0 * v if v > 0 else 0.1


# --------------------------------------------------------------------------- serve


def start_server(host: str, port: int):
    import viser

    server = viser.ViserServer(host=host, port=port, verbose=False)
    return server


def address(host: str, port: int) -> str:
    shown = "localhost" if host in ("0.0.0.0", "::", "") else host
    return f"http://{shown}:{port}"


def serve(producer: _Producer, ctl: Controls, host: str, port: int, *, replay_len=None,
          speed_scale_m_per_s: float = 0.1, announce: Callable[[str], None] = print) -> int:
    """Start viser, attach the producer, block until Ctrl-C (or SIGTERM)."""
    server = start_server(host, port)
    try:
        bound = server.get_port()
        note = f" (port {port} was busy)" if port and bound != port else ""
        announce(f"tdem view: open {address(host, bound)} in a browser{note}; Ctrl-C stops")

        @server.on_client_connect
        def _(client):
            announce(f"tdem view: client {client.client_id} connected ({len(server.get_clients())} open)")

        @server.on_client_disconnect
        def _(client):
            announce(f"tdem view: client {client.client_id} left")

        panel = Panel(server, ctl, replay_len=replay_len, speed_scale_m_per_s=speed_scale_m_per_s)
        producer.setup_scene(server, panel)
        producer.write_status(force=True, address=address(host, bound), port=bound)
        producer.attach.set()
        while producer.is_alive():
            producer.join(0.25)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        producer.stop_event.set()
        producer.join(timeout=30.0)
        server.stop()
        announce("tdem view: stopped")
