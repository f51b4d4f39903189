"""A run's configuration: everything its result depends on, as written to config.json. Robot and
world processes can be started from such a file (`--run-config`), so every part of a distributed
run sees exactly the same scenario, parameters and seed."""

from __future__ import annotations

import functools
import hashlib
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm import __version__
from swarm.params import BrainParams, ParamsError
from swarm.wire import robot_id
from worldsim.scenario import Scenario, ScenarioError


@functools.cache
def code_commit() -> str | None:
    """The git commit of the code that runs (with "+dirty" for uncommitted changes), when it runs from
    a checkout: `version` alone cannot say which code made a result. None for an installed package."""
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None
    try:
        git = ["git", "--no-optional-locks", "-C", str(root)]  # never takes the index lock of a user's git
        head = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "") if head else None


# What a trace is computed with beyond the run's flags: raised when a change of the code moves every trace (2: the
# portable arithmetic and draws of worldsim.portable_math). It is part of the run id, so a process of another
# version (a host not yet upgraded, a run saved before) is refused as another run, not mixed into this one.
TRACE_VERSION = 2


@dataclass(frozen=True)
class RunSpec:
    scenario: Scenario
    params: BrainParams
    seed: int
    steps: int
    log_every: int = 100

    @property
    def robots(self) -> int:
        return self.scenario.robots

    @property
    def robot_ids(self) -> list[str]:
        """Every robot's id in this run, r00 first (padded to the swarm's size: swarm.wire.robot_id)."""
        return [robot_id(i, self.robots) for i in range(self.robots)]

    @property
    def run_id(self) -> str:
        """What the run's result depends on (seed, steps, scenario, brain, TRACE_VERSION), hashed: saved states
        carry it, so a process started for another run does not resume them."""
        key = {"seed": self.seed, "steps": self.steps, "scenario": self.scenario.to_dict(),
               "brain": self.params.to_dict(), "trace_version": TRACE_VERSION}
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]

    def to_config(self, engine: str, **extra: Any) -> dict[str, Any]:
        return {
            "package": "asico-swarm", "version": __version__, "commit": code_commit(), "engine": engine,
            "run_id": self.run_id, "trace_version": TRACE_VERSION, "seed": self.seed, "steps": self.steps,
            "robots": self.robots,
            "log_every": self.log_every,
            "policy": self.params.policy, "scenario": self.scenario.to_dict(), "brain": self.params.to_dict(),
            **extra,
        }


# what differs, in this order: what the run id hashes (the robot count and policy once, in the scenario's and
# brain's tables), then the code's version, which is no part of it but says why a trace_version differs
RUN_KEYS = ("seed", "steps", "trace_version", "scenario", "brain", "version")


def run_differences(mine: dict[str, Any], theirs: Any, limit: int = 4) -> list[str]:
    """What of a run's config differs between this process's (`mine`) and another's (`theirs`, any JSON), as
    short `key: here, there` strings, nested tables by dotted key (`brain.max_age`), at most `limit` and then a
    count: a refusal that names the flag to mend, not only two run ids."""
    if not isinstance(theirs, dict) or not all(key in theirs for key in ("seed", "steps", "scenario")):
        return []  # not a config of this package's runs (another codebase's world): nothing to name
    found: list[str] = []

    def walk(prefix: str, a: Any, b: Any) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for key in sorted(set(a) | set(b)):
                walk(f"{prefix}.{key}", a.get(key), b.get(key))
        elif a != b:
            found.append(f"{prefix.lstrip('.')}: {json.dumps(a)} here, {json.dumps(b)} there")

    for key in RUN_KEYS:
        walk(key, mine.get(key), theirs.get(key))
    return found[:limit] + ([f"{len(found) - limit} more"] if len(found) > limit else [])


def log_every_of(config: Any) -> int | None:
    """The status interval a run's config gives, if it gives a good one (a positive integer): it is no part of
    the run id, so a resume and a robot read it from the run's own config, not from their flags."""
    every = config.get("log_every") if isinstance(config, dict) else None
    return every if isinstance(every, int) and not isinstance(every, bool) and every > 0 else None


def load_run_config(path: Path) -> RunSpec:
    try:
        raw = json.loads(Path(path).read_text())
        if not isinstance(raw, dict) or not isinstance(raw.get("scenario"), dict):
            raise ScenarioError(f"{path} is not a run's config.json (it has no scenario table); give the config.json "
                                "or run_config.json of a run folder")
        return RunSpec(scenario=Scenario.from_dict(raw["scenario"]), params=BrainParams.from_dict(raw["brain"]),
                       seed=int(raw["seed"]), steps=int(raw["steps"]), log_every=int(raw.get("log_every", 100)))
    except ScenarioError:
        raise
    except FileNotFoundError:
        raise ScenarioError(f"run config {path} does not exist") from None
    except OSError as exc:  # a folder, say: one line that names the flag's file
        raise ScenarioError(f"run config {path}: cannot read it ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, ParamsError) as exc:
        raise ScenarioError(f"run config {path} is not a valid config.json: {exc}") from None
