"""The simulators `contextflow-collect` and `contextflow-eval` know, by `--sim` name.

A sim is a `SimSpec`: how to list and resolve its tasks, build a driver (`SimEnv`) and its scripted expert.
Adding a simulator is adding a driver, an expert and one entry in `SIMS`; the CLIs and the rollout loop are shared.
The simulators are imported lazily, so `--sim aloha` never imports LIBERO and the other way round (the LIBERO
driver's module is light: it imports LIBERO when it lists or builds a task).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .base import Expert, SimEnv
from ..robots.aloha import ROBOT as ALOHA
from ..robots.libero import ROBOT as PANDA
from .aloha_suites import SUITES as ALOHA_SUITES
from .libero import SUITES as LIBERO_SUITES


@dataclass(frozen=True)
class SimSpec:
    name: str
    fps: int  # the dataset's fps label
    control_hz: int  # actions per second of the sim (videos play at control_hz / replan)
    robot_type: str  # written into datasets' info.json: the robot's name there (robots/)
    layout: str  # dataset column names: a contextflow.datasets.LAYOUTS key
    suites: tuple[str, ...]
    default_suite: str
    # suite -> the task ids of the suite, in order (what --tasks selects from)
    list_tasks: Callable[[str], list[str]]
    # (suite, task given by the user: index, id or language) -> task id
    resolve_task: Callable[[str, str], str]
    # (suite, task id, image_size, render, cameras or None, seed, options) -> driver
    make_env: Callable[..., SimEnv]
    make_expert: Callable[[SimEnv], Expert]
    # -> the exceptions by which the sim says its physics diverged under the actions given (an episode that raises one
    # failed; evaluation reports it and goes on with the next trial)
    physics_errors: Callable[[], tuple[type[BaseException], ...]] = lambda: ()

    def check_suite(self, suite: str | None) -> str:
        suite = suite or self.default_suite
        if suite not in self.suites:
            raise ValueError(f"--suite: {self.name} has suites {', '.join(self.suites)}, got {suite!r}")
        return suite


# --- LIBERO ------------------------------------------------------------------------------------------------------
def _libero_tasks(suite: str) -> list[str]:
    from .libero import list_tasks

    return [str(t.index) for t in list_tasks(suite)]


def _libero_resolve(suite: str, task: str) -> str:
    from .libero import find_task

    return str(find_task(suite, task).index)


def _libero_env(suite: str, task: str, image_size, render: bool = True, cameras=None, seed: int = 0,
                render_size: int = 256, fast_render: bool = False, **_) -> SimEnv:
    from .libero import LiberoEnv

    env = LiberoEnv(suite, int(task), image_size=image_size, render=render, render_size=render_size,
                    fast_render=fast_render)
    if cameras:  # the server may want a subset of the two cameras, in its order
        unknown = [c for c in cameras if c not in env.cameras]
        if unknown:
            env.close()
            raise ValueError(f"the model wants cameras {list(cameras)}; LIBERO has {list(env.cameras)}")
        env.cameras = tuple(cameras)
    return env


def _libero_expert(env: SimEnv) -> Expert:
    from .libero_expert import LiberoPickPlaceExpert

    return LiberoPickPlaceExpert()


# --- ALOHA (driver and expert: sim_clients/aloha.py, aloha_expert.py) --------------------------------------------
def _aloha_tasks(suite: str) -> list[str]:
    from .aloha import TASKS
    from .aloha_suites import list_configs

    return list(TASKS) if suite == "aloha" else list_configs(suite)  # gym-aloha's tasks, or a suite's configurations


def _aloha_resolve(suite: str, task: str) -> str:
    from .aloha import resolve_task

    tasks = _aloha_tasks(suite)
    if str(task).isdigit() and int(task) < len(tasks):
        return tasks[int(task)]
    return resolve_task(task)


def _aloha_env(suite: str, task: str, image_size, render: bool = True, cameras=None, seed: int = 0,
               fixed_size=None, **_) -> SimEnv:
    from .aloha import make_aloha_env

    return make_aloha_env(task, image_size=tuple(image_size), cameras=tuple(cameras or ("top",)), seed=seed,
                          fixed_size=fixed_size)


def _aloha_expert(env: SimEnv) -> Expert:
    from .aloha_expert import make_aloha_expert

    return make_aloha_expert(env.task)


def _aloha_physics_errors() -> tuple[type[BaseException], ...]:
    from dm_control.rl.control import PhysicsError  # MuJoCo's bad-acceleration warning, raised by dm_control

    return (PhysicsError,)


SIMS: dict[str, SimSpec] = {
    "libero": SimSpec("libero", fps=10, control_hz=int(PANDA.control_hz), robot_type=PANDA.dataset_name, layout="libero",
                      suites=LIBERO_SUITES,
                      default_suite="libero_object", list_tasks=_libero_tasks, resolve_task=_libero_resolve,
                      make_env=_libero_env, make_expert=_libero_expert),
    "aloha": SimSpec("aloha", fps=50, control_hz=int(ALOHA.control_hz), robot_type=ALOHA.dataset_name, layout="lerobot",
                     suites=("aloha", *ALOHA_SUITES),
                     default_suite="aloha",
                     list_tasks=_aloha_tasks, resolve_task=_aloha_resolve, make_env=_aloha_env,
                     make_expert=_aloha_expert, physics_errors=_aloha_physics_errors),
}


def get_sim(name: str) -> SimSpec:
    if name not in SIMS:
        raise ValueError(f"--sim: expected one of {', '.join(SIMS)}, got {name!r}")
    return SIMS[name]


def suite_help() -> str:
    """--suite's help text, from `SIMS` (the CLIs share it)."""
    return "suite: " + "; ".join(f"{s.name}: {', '.join(s.suites)} (unset: {s.default_suite})" for s in SIMS.values())


def select_tasks(spec: SimSpec, suite: str, tasks: list[str] | None) -> list[str]:
    """Task ids for --tasks (indices, ids or language; all of the suite when empty), without duplicates."""
    if not tasks:
        return spec.list_tasks(suite)
    return list(dict.fromkeys(spec.resolve_task(suite, t) for t in tasks))
