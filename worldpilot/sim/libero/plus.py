"""LIBERO-Plus's released instances (`--suite libero-plus --libero-plus-root DIR`), read from a user's clone.

DIR is a clone of the benchmark (github.com/sylvestf/LIBERO-plus), with or without its asset archive unpacked. Its
`libero/libero/benchmark/task_classification.json` lists, per suite, the instances as (id, name, category,
difficulty_level); instance id i of a suite is entry i - 1, and its name says what it perturbs (docs/libero.md,
"LIBERO-Plus's official instances", has the conventions with their formulas):

- camera, robot, noise, language: `<task>[_language_K]_view_H_V_S_ER_EV_initstate_I[_noise_N]`, on the task's own
  BDDL (`<task>_language_K.bddl` for a language instance) and initial states;
- light `<task>_light_K`, background `<task>_table_K` / `<task>_tb_K`: BDDLs whose problem class loads another
  scene or texture style (LIBERO-Plus's simulator package and, mostly, its asset archive);
- layout `<task>_add_K` (new objects, asset archive) and `<task>_levelL_sampleM` (moved regions, stock objects):
  their own BDDL and one saved initial state under `init_files/libero_newobj/`.

`catalog(root, ...)` -> the selected `Instance`s, each knowing its BDDL, its initial state file, the instruction the
benchmark gives (built from the file name, suffix included, as the benchmark does; `instruction="base"` gives the
task's own instead), its camera / robot / noise settings, and what it needs that is missing (`needs`: an empty
tuple when it runs). Nothing of the benchmark is copied into this project: the files are read from DIR.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import pickle
import re
import sys
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from worldpilot.settings import setting
from worldpilot.sim.libero.tasks import MAX_STEPS, SUITE_TASKS
from worldpilot.sim.libero.tasks import instruction as task_instruction

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
CATEGORIES = {"Camera Viewpoints": "camera", "Robot Initial States": "robot", "Language Instructions": "language",
              "Light Conditions": "light", "Background Textures": "background", "Sensor Noise": "noise",
              "Objects Layout": "layout"}
COLUMNS = ("camera", "robot", "language", "light", "background", "noise", "layout")  # the leaderboard's order
CLASSIFICATION = Path("libero", "libero", "benchmark", "task_classification.json")
BDDL_DIR = Path("libero", "libero", "bddl_files")
INIT_DIR = Path("libero", "libero", "init_files")
ASSET_DIR = Path("libero", "libero", "assets")

# the camera: the agentview turns V deg about the world y axis through PIVOT, then H deg about the world z axis,
# then its distance from PIVOT scales by S / 100; then only its orientation turns ER deg about z and EV about y.
# Each intermediate position and quaternion is rounded to 4 decimals, as the benchmark does.
PIVOT = np.array([0.0, 0.0, 0.8])
# the robot: instance initstate I > 0 replaces the arm's initial joint vector by PANDA_HOME + u_I * 0.1 ceil(I / 100)
# rad, u_I the I-th of 500 unit 7-D directions drawn from numpy's legacy generator seeded 42, one standard normal
# 7-vector each, in order (checked against all 500 of the benchmark's robot classes: equal to 5e-9)
PANDA_HOME = np.array([0.0, -1.61037389e-01, 0.0, -2.44459747, 0.0, 2.22675220, np.pi / 4])
ROBOT_VARIANTS = 500

_VIEW = re.compile(r"^(?P<base>.+?)(?:_language_(?P<lang>\d+))?_view_(?P<h>-?\d+)_(?P<v>-?\d+)_(?P<s>\d+)_"
                   r"(?P<er>-?\d+)_(?P<ev>-?\d+)_initstate_(?P<i>\d+)(?:_noise_(?P<n>\d+))?$")
_OTHER = re.compile(r"^(?P<base>.+?)_(?P<kind>light|table|tb|add)_(?P<k>\d+)$")
_LEVEL = re.compile(r"^(?P<base>.+?)(?:_moved)?_level(?P<l>\d+)_sample(?P<m>\d+)$")  # libero_goal: _moved_level


@dataclass(frozen=True)
class Instance:
    """One released instance and how to run it (picklable: eval workers receive it)."""

    suite: str
    id: int
    name: str
    axis: str  # one of COLUMNS
    level: int  # the benchmark's difficulty label, 1..5 (0: unlabelled)
    task: str  # this project's task name, '<suite>/<base task>'
    bddl: str  # the BDDL file the benchmark loads
    init: str  # its initial-state file
    init_index: int  # the state used (the benchmark's one trial starts from its first)
    own_scene: bool  # the BDDL builds another scene than the task's (layout, light, background)
    instruction: str
    view: tuple[int, int, int, int, int] = (0, 0, 100, 0, 0)  # H, V, S, ER, EV
    robot: int = 0  # initstate I (0: the arm's own start)
    noise: int = 0  # _noise_N (0: none)
    problem: str = ""  # the BDDL's problem class
    needs: tuple[str, ...] = ()  # what is missing to run it (empty: it runs)
    # a background instance whose problem class only sets floor / wall styles the installed simulator has: (its
    # parent problem class, floor style, wall style), built as that parent with those styles
    styles: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        return f"plus/{self.suite}/{self.id}"

    @property
    def max_steps(self) -> int:
        return MAX_STEPS[self.suite]

    @property
    def runnable(self) -> bool:
        return not self.needs

    @property
    def active(self) -> bool:  # an env's `set_perturbation` keeps it (as an active `Perturbation`)
        return True

    @staticmethod
    def from_dict(d: dict) -> Instance:
        """An Instance from `dataclasses.asdict` (as eval_config.json holds it: tuples as lists)."""
        return Instance(**{k: tuple(v) if k in ("view", "needs", "styles") else v for k, v in d.items()})

    def corrupt_image(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The agentview frame under the instance's sensor noise (as `Perturbation.corrupt_image`)."""
        from worldpilot.sim.libero.plus_noise import corrupt

        return corrupt(img, self.noise, rng) if self.noise else img


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays only: LIBERO's initial-state files are torch.save archives of one ndarray."""

    _ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
                ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "scalar"),
                ("numpy._core.multiarray", "scalar"), ("_codecs", "encode")}  # protocol 2 pickles bytes so

    def find_class(self, module, name):
        if (module, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(f"expected only numpy arrays, found {module}.{name}")
        return getattr(importlib.import_module(module), name)


def load_states(path: str | Path) -> np.ndarray:
    """The saved initial states of a LIBERO-Plus initial-state file (LIBERO's torch.save of one ndarray; read
    without executing code), as (n, state_dim); a converted `<path>.npz` is read when there is one."""
    path = Path(path)
    npz = Path(str(path) + ".npz")
    if npz.is_file():
        with np.load(npz, allow_pickle=False) as z:
            states = z["states"]
    else:
        try:
            with zipfile.ZipFile(path) as z:
                member = next(n for n in z.namelist() if n.endswith("data.pkl"))
                states = _ArrayUnpickler(io.BytesIO(z.read(member))).load()
        except (zipfile.BadZipFile, StopIteration, pickle.UnpicklingError) as err:
            raise ValueError(f"{path}: expected LIBERO's initial-state file (a torch.save zip of one numpy array), "
                             f"could not read it ({err})") from None
    states = np.asarray(states, dtype=np.float64)
    return states.reshape(1, -1) if states.ndim == 1 else states


def robot_init_qpos(i: int) -> np.ndarray:
    """The arm's initial joints of robot variant `i` (1..500)."""
    if not 1 <= int(i) <= ROBOT_VARIANTS:
        raise ValueError(f"initstate: expected 1..{ROBOT_VARIANTS}, found {i}")
    rs = np.random.RandomState(42)
    d = rs.randn(int(i), 7)[-1]
    return PANDA_HOME + d / np.linalg.norm(d) * 0.1 * int(np.ceil(int(i) / 100))


# --- quaternions (w, x, y, z) -------------------------------------------------------------------------------------


def _axis_quat(axis, deg: float) -> np.ndarray:
    a = np.deg2rad(deg) / 2
    return np.concatenate([[np.cos(a)], np.sin(a) * np.asarray(axis, float)])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _qmul(_qmul(q, np.concatenate([[0.0], v])), q * np.array([1, -1, -1, -1]))[1:]


def _unit(q) -> np.ndarray:
    q = np.asarray(q, float)
    return q / np.linalg.norm(q)


def camera_pose(pos, quat, view: tuple[int, int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The agentview (`pos`, `quat` (w, x, y, z) in the world frame) of an instance's `view` = (H, V, S, ER, EV)."""
    h, v, s, er, ev = (int(x) for x in view)
    pos, quat = np.asarray(pos, float), _unit(quat)
    r4 = lambda a: np.round(a, 4)  # noqa: E731
    if v != 0:  # about the world y axis through PIVOT; positive V turns x toward z (the camera rises)
        qy = _axis_quat((0, 1, 0), -v)
        pos, quat = r4(_rotate(qy, pos - PIVOT) + PIVOT), r4(_qmul(qy, quat))
    qz = _axis_quat((0, 0, 1), h)  # about the world z axis through the origin
    pos, quat = r4(_rotate(qz, pos)), r4(_qmul(qz, _unit(quat)))
    if s != 100:
        pos = r4(PIVOT + (pos - PIVOT) * (s / 100.0))
    if er != 0:
        quat = r4(_qmul(_axis_quat((0, 0, 1), er), _unit(quat)))
    if ev != 0:
        quat = r4(_qmul(_axis_quat((0, 1, 0), -ev), _unit(quat)))
    return pos, _unit(quat)


# --- the catalog --------------------------------------------------------------------------------------------------


def _words(name: str) -> str:
    """The benchmark's instruction for a non-language instance: the file name's words (a libero_10 name without its
    scene prefix), suffix included."""
    if name[0].isupper():
        name = name[name.find("SCENE") + (8 if "SCENE10" in name else 7):]
    return " ".join(name.split("_"))


def bddl_language(path: str | Path) -> str:
    text = Path(path).read_text()
    m = re.search(r"\(:language\s+([^)]*)\)", text)
    if m is None:
        raise ValueError(f"{path}: expected a (:language ...) line in the BDDL, found none")
    return " ".join(m.group(1).split())


def _problem_of(text: str) -> str:
    """A BDDL's problem class."""
    m = re.search(r"\(problem\s+([^)\s]+)\)", text)
    return m.group(1) if m else ""


def as_problem(text: str, problem: str) -> str:
    """The BDDL `text` with its problem class replaced by `problem`."""
    return re.sub(r"\(problem\s+[^)\s]+\)", f"(problem {problem})", text, count=1)


def _objects_of(text: str) -> list[str]:
    """The object categories a BDDL's (:objects ...) block declares."""
    m = re.search(r"\(:objects(.*?)\)", text, re.S)
    return [] if m is None else re.findall(r"-\s*([A-Za-z0-9_]+)", m.group(1))


def _level(entry: dict) -> int:
    """The difficulty label 1..5; 0 for the instances the benchmark left unlabelled (121 of libero_goal's light
    instances at 4976dc3: `null`)."""
    lv = entry.get("difficulty_level")
    return 0 if lv is None else int(lv)


def parse(root: str | Path, suite: str, entry: dict, instruction: str = "benchmark") -> Instance:
    """One task_classification.json entry of `suite` -> an Instance (its `needs` not yet checked)."""
    if instruction not in ("benchmark", "base"):
        raise ValueError(f"instruction: expected 'benchmark' or 'base', found {instruction!r}")
    root = Path(root)
    name, axis = entry["name"], CATEGORIES.get(entry.get("category"))
    if axis is None:
        raise ValueError(f"{CLASSIFICATION} {suite} id {entry.get('id')}: category: expected one of "
                         f"{list(CATEGORIES)}, found {entry.get('category')!r}")
    bddl_dir, init_dir = root / BDDL_DIR / suite, root / INIT_DIR / suite
    common = dict(suite=suite, id=int(entry["id"]), name=name, axis=axis, level=_level(entry), init_index=0)
    m = _VIEW.match(name)
    if m:
        base = m.group("base")
        bddl = bddl_dir / (f"{base}_language_{m.group('lang')}.bddl" if m.group("lang") else f"{base}.bddl")
        words = bddl_language(bddl) if m.group("lang") and bddl.is_file() else _words(name)
        inst = Instance(**common, task=f"{suite}/{base}", bddl=str(bddl), init=str(init_dir / f"{base}.pruned_init"),
                        own_scene=False, instruction=words,
                        view=tuple(int(m.group(k)) for k in ("h", "v", "s", "er", "ev")),
                        robot=int(m.group("i")), noise=int(m.group("n") or 0))
    else:
        m = _OTHER.match(name) or _LEVEL.match(name)
        if m is None:
            raise ValueError(f"{CLASSIFICATION} {suite} id {entry['id']}: name {name!r}: expected one of the "
                             "benchmark's patterns (_view_..._initstate_I, _light_K, _table_K, _tb_K, _add_K, "
                             "_levelL_sampleM)")
        base = m.group("base")
        newobj = "kind" not in m.groupdict() or m.group("kind") == "add"
        init = root / INIT_DIR / "libero_newobj" / suite / f"{name}.pruned_init" if newobj else \
            init_dir / f"{base}.pruned_init"
        inst = Instance(**common, task=f"{suite}/{base}", bddl=str(bddl_dir / f"{name}.bddl"), init=str(init),
                        own_scene=True, instruction=_words(name))
    if inst.task.split("/", 1)[1] not in SUITE_TASKS[suite]:
        raise ValueError(f"{CLASSIFICATION} {suite} id {entry['id']}: name {name!r}: its task "
                         f"{inst.task.split('/', 1)[1]!r} is not one of {suite}'s")
    if instruction == "base" and axis != "language":  # a language instance's is its own BDDL's either way
        inst = replace(inst, instruction=task_instruction(inst.task))
    return inst


def read_classification(root: str | Path) -> dict:
    path = Path(root) / CLASSIFICATION
    if not path.is_file():
        raise FileNotFoundError(f"--libero-plus-root: expected a clone of LIBERO-Plus with {CLASSIFICATION}, found "
                                f"no {path} (git clone https://github.com/sylvestf/LIBERO-plus)")
    data = json.loads(path.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of suites {list(SUITES)}, found a {type(data).__name__}")
    bad = [s for s in data if s not in SUITES and s != "libero_90"]
    if bad:
        raise ValueError(f"{path}: expected suites {list(SUITES)}, found {bad}")
    return data


def catalog(root: str | Path, suites=("libero_object",), categories=COLUMNS, levels=(1, 2, 3, 4, 5),
            limit: int | None = None, instruction: str = "benchmark", check=None) -> list[Instance]:
    """The selected instances, by suite, category (COLUMNS' order) and id. `limit` keeps at most n of each (suite,
    category)'s runnable instances, evenly spaced over its ids (its tasks and levels all appear, and the same n gives
    the same sample), and every one that cannot run here (so the report counts what it skipped). `check(instance)
    -> needs` says what is missing (default: `requirements`, with the background styles emulated)."""
    data = read_classification(root)
    for s in suites:
        if s not in SUITES:
            raise ValueError(f"--suites: expected some of {list(SUITES)}, found {s!r}")
    bad = [c for c in categories if c not in COLUMNS]
    if bad:
        raise ValueError(f"--categories: expected some of {list(COLUMNS)}, found {bad}")
    if limit is not None and limit < 1:
        raise ValueError(f"--limit: expected >= 1, found {limit}")
    check = check or requirements
    wanted = set(levels) | ({0} if set(levels) >= {1, 2, 3, 4, 5} else set())  # every level: the unlabelled too
    out = []
    for s in suites:
        for axis in (c for c in COLUMNS if c in categories):
            insts = [_checked(root, parse(root, s, e, instruction), check) for e in data.get(s, [])
                     if CATEGORIES.get(e.get("category")) == axis and _level(e) in wanted]
            runnable = [i for i in insts if i.runnable]
            if limit is not None and len(runnable) > limit:
                keep = {runnable[k].id for k in np.linspace(0, len(runnable) - 1, limit).round().astype(int)}
                insts = [i for i in insts if i.id in keep or not i.runnable]
            out += insts
    return out


def _checked(root, inst: Instance, check) -> Instance:
    """`inst` with its problem class and what it lacks here (a background instance whose styles the installed
    simulator has is built from them instead: `style_emulation`)."""
    inst = replace(inst, problem=_problem_of(Path(inst.bddl).read_text()) if os.path.isfile(inst.bddl) else "")
    inst = replace(inst, needs=tuple(check(inst)))
    if inst.needs and inst.axis == "background" and check is requirements:
        styles = style_emulation(root, inst.problem)
        if styles:
            inst = replace(inst, needs=(), styles=styles)
    return inst


# --- what an instance needs ---------------------------------------------------------------------------------------


_REGISTRY: dict = {}


def _registry() -> tuple[set[str], set[str], dict] | None:
    """The installed simulator's problem classes and object categories (lower case) and its floor / wall styles
    (read once); None without a simulator (the reason in `_REGISTRY["error"]`)."""
    if not _REGISTRY:
        try:
            from libero.libero.envs import objects as lib_objects
            from libero.libero.envs.arenas.style import STYLE_MAPPING
            from libero.libero.envs.bddl_base_domain import TASK_MAPPING
        except ImportError as err:
            _REGISTRY["error"] = str(err)
            return None
        objs = getattr(lib_objects, "OBJECTS_DICT", None) or lib_objects.get_object_dict()
        _REGISTRY["found"] = ({k.lower() for k in TASK_MAPPING}, {k.lower() for k in objs}, STYLE_MAPPING)
    return _REGISTRY.get("found")


def requirements(inst: Instance) -> list[str]:
    """What is missing to run `inst` here: its files in the clone, its problem class or object categories in the
    installed simulator (light and background instances need LIBERO-Plus's own package, `_add_` ones its new
    objects), one line each."""
    missing = [f"file {p}" for p in (inst.bddl, inst.init) if not os.path.isfile(p)]
    if missing:
        return missing
    reg = _registry()
    if reg is None:
        return [f"the LIBERO simulator (make install-libero; {_REGISTRY['error']})"]
    problems, objects, _ = reg
    text = Path(inst.bddl).read_text()
    problem = inst.problem or _problem_of(text)
    needs = []
    if problem.lower() not in problems:
        needs.append(f"problem class {problem} (LIBERO-Plus's simulator package: pip install -e <clone>, with its "
                     "asset archive unpacked into <clone>/libero/libero/assets)")
    absent = sorted({o for o in _objects_of(text) if o.lower() not in objects})
    if absent:
        needs.append(f"objects {', '.join(absent)} (LIBERO-Plus's asset archive and simulator package)")
    return needs


_CLASS = re.compile(r"class (\w+)\((\w+)\):\s*\n\s*def __init__\(self[^)]*\):\s*\n(.*?)(?=\n@register_problem|\nclass |\Z)",
                    re.S)
_STYLES: dict[str, dict] = {}


def _problem_classes(root: str | Path) -> dict[str, tuple[str, dict[str, str]]]:
    """{problem class (lower case): (its parent class, the string settings its __init__ makes)} from the clone's
    problem files (read, not imported)."""
    key = str(Path(root).resolve())
    if key not in _STYLES:
        found = {}
        for f in sorted((Path(root) / "libero" / "libero" / "envs" / "problems").glob("*.py")):
            for m in _CLASS.finditer(f.read_text(errors="replace")):
                found[m.group(1).lower()] = (m.group(2), dict(re.findall(r'"(\w+)":\s*"([^"]*)"', m.group(3))))
        _STYLES[key] = found
    return _STYLES[key]


def style_emulation(root: str | Path, problem: str) -> tuple[str, str, str] | None:
    """(parent class, floor style, wall style) when `problem` (a background instance's class) only sets floor and
    wall styles that the installed simulator has, on a parent class it has: then the instance is that parent with
    those styles, the same scene. None otherwise (a scene XML or a texture of the asset archive)."""
    entry = _problem_classes(root).get(problem.lower())
    reg = _registry()
    if entry is None or set(entry[1]) != {"floor_style", "wall_style"} or reg is None:
        return None
    (parent, props), (problems, _, styles) = entry, reg
    if parent.lower() not in problems or props["floor_style"] not in styles["floor"] \
            or props["wall_style"] not in styles["wall"]:
        return None
    return parent, props["floor_style"], props["wall_style"]


def need_kind(needs) -> str:
    """One line for what an instance lacks, the same for every instance that lacks the same kind of thing."""
    first = needs[0]
    if first.startswith("problem class "):
        return ("problem classes only LIBERO-Plus's simulator package has (pip install -e <clone>, with its asset "
                "archive unpacked into <clone>/libero/libero/assets)")
    if first.startswith("objects "):
        return "objects only LIBERO-Plus's asset archive has (and its simulator package)"
    if first.startswith("file "):
        return "files missing from the clone"
    return first


def summary(instances) -> dict[str, dict[str, int]]:
    """{axis: {"selected", "runnable"}} over `instances`."""
    out = {a: {"selected": 0, "runnable": 0} for a in COLUMNS}
    for i in instances:
        out[i.axis]["selected"] += 1
        out[i.axis]["runnable"] += i.runnable
    return out


# --- the command line (eval and collect) ----------------------------------------------------------------------


def _listed(allowed) -> "callable":
    """A flag's parser: a comma-separated list of names from `allowed`, as a tuple."""
    import argparse

    def parse(text: str) -> tuple[str, ...]:
        names = [x.strip() for x in text.split(",") if x.strip()]
        bad = [n for n in names if n not in allowed]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"expected some of {list(allowed)}, found {bad or text!r}")
        return tuple(names)

    return parse


@dataclass(frozen=True)
class PlusSelection:
    """Which of LIBERO-Plus's released instances `--suite libero-plus` takes (`eval`, `collect`): the flags of a
    group of their own (worldpilot/settings.py); `opts` is the dict `select` and `evaluate(libero_plus=...)` take."""

    libero_plus_root: Path | None = setting(None, "a clone of https://github.com/sylvestf/LIBERO-plus (its asset "
                                                  "archive unpacked or not)", kind=Path)
    suites: tuple[str, ...] = setting(("libero_object",), "comma-separated LIBERO suites whose instances are taken",
                                      kind=_listed(SUITES))
    categories: tuple[str, ...] | None = setting(None, "comma-separated categories: camera, robot, language, light, "
                                                       "background, noise, layout (None: all); eval's --levels keeps "
                                                       "those difficulty labels", kind=_listed(COLUMNS))
    limit: int | None = setting(None, "at most n of each (suite, category)'s runnable instances, evenly spaced over "
                                      "its ids (None: all); those that cannot run here are counted as skipped either "
                                      "way", kind=int)
    libero_plus_instruction: str = setting("benchmark", "benchmark: the instruction the benchmark gives (built from "
                                                        "the instance's file name, suffix included, except language "
                                                        "instances); base: the task's own",
                                           choices=("benchmark", "base"))

    def opts(self, suite: str) -> dict | None:
        """The `libero_plus` selection of a command run on `suite` (None for another suite than libero-plus)."""
        if suite != "libero-plus":
            return None
        return {"root": self.libero_plus_root, "suites": self.suites, "categories": self.categories,
                "limit": self.limit, "instruction": self.libero_plus_instruction}


PLUS_GROUP = (PlusSelection, "LIBERO-Plus's released instances (--suite libero-plus; docs/libero.md)")  # `nested`


def select(opts: dict | None, levels=(1, 2, 3, 4, 5)) -> tuple[list[Instance], list[Instance]]:
    """(runnable, skipped) instances of a `--suite libero-plus` selection (`PlusSelection.opts`' dict); prints one line per
    kind of reason an instance is skipped."""
    if not opts or not opts.get("root"):
        raise ValueError("--suite libero-plus: expected --libero-plus-root DIR (a clone of "
                         "https://github.com/sylvestf/LIBERO-plus), found none")
    everything = catalog(opts["root"], suites=opts.get("suites") or ("libero_object",),
                         categories=opts.get("categories") or COLUMNS, levels=tuple(levels), limit=opts.get("limit"),
                         instruction=opts.get("instruction", "benchmark"))
    run = [i for i in everything if i.runnable]
    skipped = [i for i in everything if not i.runnable]
    reasons: dict[tuple[str, str], int] = {}
    for i in skipped:
        reasons[(i.axis, need_kind(i.needs))] = reasons.get((i.axis, need_kind(i.needs)), 0) + 1
    for (axis, why), n in sorted(reasons.items()):
        print(f"[libero-plus] skipping {n} {axis} instance(s): need {why}", file=sys.stderr)
    return run, skipped
