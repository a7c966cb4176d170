"""LIBERO's four evaluation suites: task names, instructions, episode lengths, and held-out rewordings.

A task is named `<suite>/<bddl name>`, e.g. `libero_object/pick_up_the_milk_and_place_it_in_the_basket`; the
40 tasks of libero_spatial, libero_object, libero_goal and libero_10 are accepted, LIBERO-Object's 10 are the
default set. The lists and instructions are the benchmark's own (`libero.libero.benchmark`, task order 0), kept
here so that task names can be checked without the simulator installed. Max steps per suite are the ones
LIBERO's evaluations use (openpi, LIBERO-Plus).
"""

from __future__ import annotations

import re

import numpy as np

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}

_BOWL = "pick_up_the_black_bowl_{}_and_place_it_on_the_plate"
_SPATIAL = tuple(_BOWL.format(w) for w in (
    "between_the_plate_and_the_ramekin", "next_to_the_ramekin", "from_table_center", "on_the_cookie_box",
    "in_the_top_drawer_of_the_wooden_cabinet", "on_the_ramekin", "next_to_the_cookie_box", "on_the_stove",
    "next_to_the_plate", "on_the_wooden_cabinet"))
_OBJECT = tuple(f"pick_up_the_{o}_and_place_it_in_the_basket" for o in (
    "alphabet_soup", "cream_cheese", "salad_dressing", "bbq_sauce", "ketchup", "tomato_sauce", "butter", "milk",
    "chocolate_pudding", "orange_juice"))
_GOAL = ("open_the_middle_drawer_of_the_cabinet", "put_the_bowl_on_the_stove", "put_the_wine_bottle_on_top_of_the_cabinet",
         "open_the_top_drawer_and_put_the_bowl_inside", "put_the_bowl_on_top_of_the_cabinet",
         "push_the_plate_to_the_front_of_the_stove", "put_the_cream_cheese_in_the_bowl", "turn_on_the_stove",
         "put_the_bowl_on_the_plate", "put_the_wine_bottle_on_the_rack")
_LONG = ("LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
         "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
         "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
         "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
         "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
         "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
         "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
         "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
         "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
         "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it")
SUITE_TASKS = {"libero_spatial": _SPATIAL, "libero_object": _OBJECT, "libero_goal": _GOAL, "libero_10": _LONG}

ALL_TASKS = tuple(f"{s}/{t}" for s in SUITES for t in SUITE_TASKS[s])
DEFAULT_TASKS = tuple(f"libero_object/{t}" for t in _OBJECT)


def check_task(task: str) -> None:
    if task not in ALL_TASKS:
        raise KeyError(f"task: expected a LIBERO task '<suite>/<name>' with suite in {list(SUITES)}, found {task!r}; "
                       f"the default set is {list(DEFAULT_TASKS)}")


def split(task: str) -> tuple[str, int]:
    """-> (suite name, index of the task in the benchmark's order)."""
    check_task(task)
    suite, name = task.split("/", 1)
    return suite, SUITE_TASKS[suite].index(name)


def instruction(task: str) -> str:
    """The benchmark's language instruction (its `Task.language`: the bddl name without the scene prefix)."""
    check_task(task)
    name = task.split("/", 1)[1]
    return " ".join(re.sub(r"^[A-Z_]+SCENE\d+_", "", name).split("_"))


def max_steps(task: str) -> int:
    return MAX_STEPS[split(task)[0]]


# --- the language axis: rewordings never used for training --------------------------------------------------------

# level 1+: the verb phrase; level 3+: the nouns (each synonym names the same thing only); frames grow with the level
_VERBS = {"pick up": ("grab", "lift", "take"), "place it": ("put it", "set it", "drop it"),
          "put": ("place", "move", "set"), "open": ("pull open",), "turn on": ("switch on", "light"),
          "push": ("slide", "shove"), "close it": ("shut it",)}
_NOUNS = {"basket": ("wicker basket",), "alphabet soup": ("can of alphabet soup",), "cream cheese": ("cream cheese pack",),
          "cream cheese box": ("box of cream cheese",),
          "salad dressing": ("salad dressing bottle",), "bbq sauce": ("barbecue sauce",),
          "ketchup": ("ketchup bottle",), "tomato sauce": ("tomato sauce can",), "butter": ("box of butter",),
          "milk": ("milk carton",), "chocolate pudding": ("chocolate pudding box",),
          "orange juice": ("orange juice carton",), "black bowl": ("dark bowl",), "ramekin": ("little ramekin",),
          "cabinet": ("cupboard",), "stove": ("cooktop",), "wine bottle": ("bottle of wine",),
          "moka pot": ("espresso pot",), "moka pots": ("espresso pots",), "microwave": ("microwave oven",),
          "caddy": ("desk caddy",), "mug": ("cup",), "rack": ("wine rack",), "cookie box": ("box of cookies",)}
_FRAMES = {1: ("{p}",), 2: ("please {p}", "{p}, please"), 3: ("can you {p}?", "I need you to {p}"),
           4: ("robot, {p} now", "your job: {p}"), 5: ("the scene is set; what I want is for you to {p}",
                                                      "before anything else, {p} and then stop")}


def _swap(text: str, table: dict[str, tuple[str, ...]], rng: np.random.Generator) -> str:
    """Replace every key of `table` found in `text` (longest first, one pass, whole words) by one of its values."""
    keys = sorted(table, key=len, reverse=True)
    pattern = re.compile(r"\b(" + "|".join(re.escape(k) for k in keys) + r")\b")
    return pattern.sub(lambda m: table[m.group(1)][int(rng.integers(len(table[m.group(1)])))], text)


def paraphrase(task: str, level: int, rng: np.random.Generator) -> str:
    """A held-out rewording of the task's instruction: the verbs from level 1, the nouns from level 3 on, inside a
    sentence frame that grows with the level (level 5 is indirect). Never the training instruction."""
    text = _swap(instruction(task), _VERBS, rng)
    if level >= 3:
        text = _swap(text, _NOUNS, rng)
    frames = _FRAMES[int(level)]
    return frames[int(rng.integers(len(frames)))].format(p=text)
