"""`swarm watch`: a refreshing terminal view of a running swarm, from the observer stream only.

It subscribes to asico/<swarm>/observe/world and asico/<swarm>/observe/robot/*, so it can run on
any host that reaches the swarm and never slows the run down.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from swarm import wire
from swarm.genome import GenomeLayout, Genomes
from swarm.species import species_labels
from swarm.transport import Transport

GLYPHS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ"
MAX_ROWS = 40  # arena rows drawn at most: a frame claiming a huge arena still fits the terminal
HINT_AFTER = 3.0  # seconds with no world frame before saying where else to look (frames come every ~0.1 s)
WORLD_DEFAULT = "tcp/127.0.0.1:7447"  # where `swarm world` listens by default


def run_endpoint(folder: Path) -> tuple[str, str, str | None] | None:
    """(endpoint, swarm, TLS folder or None) of a `swarm run`, from the processes file it keeps in its
    output folder."""
    for name in ("processes.json", "processes-world.json"):
        try:
            info = json.loads((folder / name).read_text())
            return str(info["endpoint"]), str(info.get("swarm", "default")), info.get("tls_dir")
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


def run_layout(folder: Path) -> GenomeLayout | None:
    """The genome layout of the run writing into `folder` (its run config), if it can be read."""
    from swarm.runconfig import load_run_config
    from worldsim.scenario import ScenarioError

    for name in ("run_config.json", "config.json"):
        try:
            params = load_run_config(folder / name).params
            return GenomeLayout(centres=params.centres, memory_max=params.memory_max)
        except ScenarioError:
            continue
    return None


def latest_run(root: Path = Path("runs")) -> Path | None:
    """The run folder under `root` whose processes file changed last (the one most likely running)."""
    files = [*root.glob("*/processes.json"), *root.glob("*/processes-world.json")]
    return max(files, key=lambda f: f.stat().st_mtime).parent if files else None


class Watcher:
    def __init__(self, transport: Transport, swarm: str, layout: GenomeLayout | None = None) -> None:
        self.keys = wire.Keys(swarm)
        self.genomes = Genomes(layout or GenomeLayout())  # the run's, for its species (default: the default run's)
        self.lock = threading.Lock()
        self.world: wire.WorldFrame | None = None
        self.robots: dict[str, wire.Status] = {}
        self.rejected = 0
        self.history: list[tuple[int, float]] = []
        self._handles = [transport.subscribe(self.keys.observe_world, self._on_world),
                         transport.subscribe(self.keys.observe_robots, self._on_robot)]

    def _on_world(self, key: str, payload: bytes) -> None:
        try:
            frame = wire.decode_world(payload)
        except wire.WireError:
            self.rejected += 1
            return
        with self.lock:
            self.world = frame
            self.history.append((frame.tick, frame.total_dirt))
            del self.history[:-200]

    def _on_robot(self, key: str, payload: bytes) -> None:
        try:
            status = wire.decode_status(payload)
        except wire.WireError:
            self.rejected += 1
            return
        with self.lock:
            self.robots[status.robot] = status

    def close(self) -> None:
        for h in self._handles:
            h.close()

    def render(self, width: int = 44) -> str:
        with self.lock:
            world, robots, history = self.world, dict(self.robots), list(self.history)
        if world is None:
            return f"waiting for the world on {self.keys.observe_world} ..."
        labels = {}
        if robots:
            ids = sorted(robots)
            genomes = [robots[r].genome for r in ids]
            g = self.genomes
            if len({x.size for x in genomes}) == 1 and genomes[0].size == g.layout.size:
                labels = dict(zip(ids, species_labels(np.stack(genomes), g).tolist(), strict=True))
        lines = [f"swarm {self.keys.swarm}  {world.mode}  tick {world.tick}/{world.steps}  "
                 f"total dirt {world.total_dirt:,.0f} ({world.total_dirt / max(world.cells, 1):.1f} a cell)  "
                 f"robots {int(world.active.sum())}/{len(world.robots)} live  "
                 f"species {len(set(labels.values())) if labels else '?'}"]
        if len(history) > 1:
            lines.append("dirt " + sparkline([d for _, d in history[-60:]]))
        # any arena a frame may claim (its sizes are only bounded by the wire) fits the terminal
        scale = max(1, int(np.ceil(world.width / width)), int(np.ceil(world.height / MAX_ROWS)))
        w, h = max(0, world.width) // scale + 1, max(0, world.height) // scale + 1
        grid = [[" "] * w for _ in range(h)]
        for rid, (x, y), live in zip(world.robots, world.pos.tolist(), world.active.tolist(), strict=True):
            cx, cy = min(max(int(x // scale), 0), w - 1), min(max(int(y // scale), 0), h - 1)
            grid[cy][cx] = GLYPHS[labels.get(rid, 0) % len(GLYPHS)] if live else "."
        lines.append("+" + "-" * w + "+")
        lines += ["|" + "".join(row) + "|" for row in reversed(grid)]
        lines.append("+" + "-" * w + "+  letters: species, '.': parked")
        lines.append(f"{'robot':<6} {'species':>7} {'tool':>6} {'gen':>4} {'utility':>8} {'energy':>7} {'queries':>8}")
        for rid in sorted(robots)[:40]:
            s = robots[rid]
            util = f"{s.utility:8.2f}" if s.utility is not None else "       -"
            tool = {1: "sweep", 2: "vacuum"}.get(s.tool, "?")
            lines.append(f"{rid:<6} {labels.get(rid, '?'):>7} {tool:>6} {s.generation:>4} {util} {s.energy:7.0f} "
                         f"{s.counters.get('queries_made', 0):>8}")
        return "\n".join(lines)


def sparkline(values: list[float]) -> str:
    bars = " ▁▂▃▄▅▆▇█"
    lo, hi = min(values), max(values)
    span = hi - lo or 1.0
    return "".join(bars[int((v - lo) / span * (len(bars) - 1))] for v in values) + f"  {values[-1]:,.0f}"


def watch(args: Any) -> int:
    from swarm.zenoh_transport import ZenohTransport, config_from_args, tune_runtime

    tune_runtime()
    transport = ZenohTransport(config_from_args(args))
    watcher = Watcher(transport, args.swarm, getattr(args, "layout", None))
    interactive = sys.stdout.isatty() and not args.once
    started = time.monotonic()
    end = started + args.seconds if args.seconds else None
    hinted = False
    try:
        while True:
            time.sleep(args.interval)
            view = watcher.render()
            if watcher.world is None and not hinted and time.monotonic() - started > HINT_AFTER:
                hinted = True
                print(f"swarm watch: no world frame yet through {', '.join(args.connect) or 'the config'} for swarm "
                      f"{args.swarm!r}; `swarm run` listens on a free port, written in <its --out>/processes.json: "
                      "pass --run FOLDER or -e ENDPOINT", file=sys.stderr, flush=True)
            if args.once:
                if watcher.world is not None or (end and time.monotonic() > end):
                    print(view)
                    return 0 if watcher.world is not None else 1
                continue
            print("\x1b[H\x1b[2J" + view if interactive else view + "\n", flush=True)
            if end and time.monotonic() > end:
                return 0
    except KeyboardInterrupt:
        return 0
    finally:
        watcher.close()
        transport.close()
