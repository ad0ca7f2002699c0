"""`tdem view SCENE|RUN_DIR`: watch a simulation live, or replay a finished run, in a browser."""
from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from tdem.errors import DataError, SceneError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view",
        help="watch a scene run live in the browser, or replay a run folder's snapshots",
        description=(
            "Serve a 3-D view of a simulation through viser. With a scene .toml file the "
            "simulation runs in the background while you watch; with a run folder written by "
            "`tdem run --snapshots N` its snapshots are replayed with a time slider. "
            "Open the printed address in a browser; Ctrl-C stops."
        ),
    )
    p.add_argument("target", metavar="SCENE|RUN_DIR", help="a scene .toml file or a run folder with snapshots/")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, this machine only; 0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=8080,
                   help="port to listen on (default 8080; the next free one is used when it is busy)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene value, as for `tdem run` (repeatable)")
    p.add_argument("--paused", action="store_true", help="start paused (press Play in the browser)")
    p.add_argument("--steps-per-frame", type=int, default=None, metavar="N",
                   help="time steps between pictures (default: chosen automatically to keep about "
                        "15 pictures a second)")
    p.add_argument("--points", action="store_true",
                   help="draw spheres as points (automatic above 200000 spheres)")
    p.add_argument("--no-bonds", action="store_true", help="start with bonds hidden")
    p.add_argument("--colour", choices=("region", "speed"), default="region",
                   help="colour spheres by region (cortex, pith) or by speed (default region)")
    p.add_argument("--sphere-size", type=float, default=1.0, metavar="F",
                   help="draw spheres at F times their radius, 0.1 to 1 (default 1); smaller shows the bonds")
    p.add_argument("--bond-threshold", type=float, default=0.0, metavar="R",
                   help="show only bonds with failure ratio max(sigma/sigma_c, tau/tau_c, stretch/separation) of at least R (default 0)")
    p.add_argument("--status-file", type=Path, default=None, metavar="PATH",
                   help="write a JSON status (clients, steps, displacement, force, plot points, "
                        "paused) to PATH a few times a second, for scripts and tests")
    p.set_defaults(func=run_view)


def _sigterm_as_interrupt() -> None:
    # Ctrl-C must stop the viewer even when it was started from a script that
    # ignores SIGINT for background jobs; SIGTERM (a test harness, a service
    # manager) stops it as cleanly.
    if threading.current_thread() is threading.main_thread():
        def handler(signum, frame):
            raise KeyboardInterrupt
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, handler)


def run_view(args) -> int:
    from tdem.engine.engine import claim_machine
    from tdem.viewer import app

    claim_machine()   # one live run in this process: split it between idle cores

    if not 0 <= args.port <= 65535:
        raise SceneError(f"--port {args.port}: a port is a number from 1 to 65535 (0 picks any free port)")
    if args.steps_per_frame is not None and args.steps_per_frame < 1:
        raise SceneError(f"--steps-per-frame {args.steps_per_frame}: give a whole number of at least 1")
    if not 0.1 <= args.sphere_size <= 1.0:
        raise SceneError(f"--sphere-size {args.sphere_size}: give a factor from 0.1 to 1")
    if not 0.0 <= args.bond_threshold <= 1.0:
        raise SceneError(f"--bond-threshold {args.bond_threshold}: give a stress ratio from 0 to 1")
    target = Path(args.target)
    ctl = app.Controls(playing=not args.paused, show_bonds=not args.no_bonds, colour_mode=args.colour,
                       sphere_scale=args.sphere_size, bond_threshold=args.bond_threshold)
    _sigterm_as_interrupt()

    if target.is_dir():
        from tdem.output.snapshots import read_snapshots

        if args.overrides:
            raise SceneError(f"--set applies to a scene file; {target} is a run folder to replay")
        series = read_snapshots(target)
        if len(series) == 0:
            raise DataError(f"{target}: the snapshot folder is empty")
        ctl.playing = False if args.paused else True
        producer = app.ReplayProducer(series, ctl, status_file=args.status_file, use_points=args.points)
        producer.start()
        print(f"tdem view: replaying {len(series)} snapshots from {series.snap_dir}", flush=True)
        return app.serve(producer, ctl, args.host, args.port, replay_len=len(series),
                         announce=_announce)

    import tdem

    scene = tdem.load_scene(target, args.overrides or None)
    ctl.steps_per_frame = int(args.steps_per_frame or scene.simulation.steps_per_batch or 50)
    ctl.auto_steps = args.steps_per_frame is None
    ctl.speed_scale_m_per_s = app.default_speed_scale(scene)

    def make_simulation(sc):
        from tdem.engine.simulation import Simulation

        return Simulation.from_scene(sc)

    producer = app.LiveProducer(scene, make_simulation, ctl, status_file=args.status_file,
                                use_points=args.points)
    print(f"tdem view: building {target} ...", flush=True)
    producer.start()
    try:
        while not producer.ready.wait(0.25):
            pass
    except KeyboardInterrupt:
        producer.stop_event.set()
        print("tdem view: stopped", flush=True)
        return 130
    if producer.error is not None:
        raise producer.error
    sim = producer.sim
    print(f"tdem view: {sim.n_particles} particles, time step {sim.dt_s:.3g} s", flush=True)
    return app.serve(producer, ctl, args.host, args.port,
                     speed_scale_m_per_s=ctl.speed_scale_m_per_s, announce=_announce)


def _announce(text: str) -> None:
    print(text, flush=True)


if __name__ == "__main__":  # pragma: no cover
    from tdem.cli import main

    sys.exit(main(["view", *sys.argv[1:]]))
