"""Held-out instruction paraphrases for the language axis (never used as training instructions).

Level 1-2 reword the verb and sentence shape, level 3 also renames the shape ("cube", "can"), level 4 also
renames colours ("crimson", "emerald") and the goal ("dish", "bin"), level 5 rewrites the whole request
indirectly. Colour and object identity stay resolvable: every synonym names one colour / one shape only.
"""

from __future__ import annotations

import numpy as np

COLOR_SYNONYMS = {
    "red": ("crimson", "scarlet", "cherry-red"),
    "green": ("emerald", "leaf-green", "grass-green"),
    "blue": ("navy", "azure", "cobalt"),
    "yellow": ("golden", "lemon", "canary-yellow"),
}
SHAPE_SYNONYMS = {"block": ("cube", "brick", "square piece"), "cylinder": ("can", "tube", "round piece")}
PLATE_SYNONYMS = ("dish", "saucer")
BOX_SYNONYMS = ("bin", "crate")
DIRECTION_SYNONYMS = {"left": ("leftward", "toward your left side"), "right": ("rightward", "toward your right side")}

# task -> five tiers (levels 1..5) of templates. {obj}, {base}: "colour shape"; {plate}: colour; {goal}: plate
# or box noun; {dir}: direction phrase.
PARAPHRASES: dict[str, tuple[tuple[str, ...], ...]] = {
    "pick_place": (
        ("move the {obj} onto the {plate} plate", "set the {obj} down on the {plate} plate"),
        ("can you put the {obj} on the {plate} plate", "the {obj} goes on the {plate} plate"),
        ("pick up the {obj} and drop it on the {plate} plate", "transfer the {obj} to the {plate} plate"),
        ("move the {obj} onto the {plate} {goal}", "lay the {obj} on the {plate} {goal}"),
        ("grab the {obj} and leave it resting on top of the {plate} {goal}",
         "I would like the {obj} sitting on the {plate} {goal}, please"),
    ),
    "place_in_container": (
        ("drop the {obj} in the box", "move the {obj} into the box"),
        ("can you put the {obj} inside the box", "the {obj} belongs in the box"),
        ("pick up the {obj} and put it in the box", "get the {obj} into the box"),
        ("move the {obj} into the {goal}", "deposit the {obj} in the {goal}"),
        ("tidy up by storing the {obj} inside the open {goal}",
         "the {obj} should end up lying in the {goal}, please"),
    ),
    "push": (
        ("shove the {obj} to the {dir}", "nudge the {obj} over to the {dir}"),
        ("can you push the {obj} to the {dir}", "the {obj} needs pushing to the {dir}"),
        ("slide the {obj} along the table to the {dir}", "push the {obj} sideways to the {dir}"),
        ("shove the {obj} {dir}", "nudge the {obj} {dir}"),
        ("without picking it up, move the {obj} {dir} across the table",
         "keep the {obj} on the table but slide it {dir}"),
    ),
    "stack": (
        ("place the {obj} on top of the {base}", "set the {obj} onto the {base}"),
        ("can you stack the {obj} on the {base}", "the {obj} goes on top of the {base}"),
        ("pick up the {obj} and stack it on the {base}", "build a tower with the {obj} on the {base}"),
        ("perch the {obj} on top of the {base}", "rest the {obj} on the {base}"),
        ("make a little tower: the {obj} balanced on the {base}",
         "I want the {obj} sitting on top of the {base}, please"),
    ),
    "open_drawer": (
        ("pull out the drawer", "slide the drawer open"),
        ("can you open the drawer", "the drawer needs to be opened"),
        ("grab the handle and open the drawer", "pull the drawer toward you"),
        ("open up the wooden drawer", "draw the drawer out"),
        ("pull the handle of the cabinet so the drawer comes out",
         "I need the drawer opened so I can reach inside"),
    ),
    "close_drawer": (
        ("shut the drawer", "slide the drawer closed"),
        ("can you close the drawer", "the drawer needs to be closed"),
        ("push the drawer back in", "push the open drawer closed"),
        ("close up the wooden drawer", "slide the drawer back into the cabinet"),
        ("the drawer is sticking out, push it all the way back",
         "tidy the cabinet by pushing its drawer shut"),
    ),
    "drawer_place": (
        ("pull the drawer open and put the {obj} in it", "open the drawer, then put the {obj} inside"),
        ("can you open the drawer and place the {obj} in it", "first open the drawer, then the {obj} goes in it"),
        ("open the drawer and store the {obj} in it", "slide the drawer out and drop the {obj} inside"),
        ("open the drawer and put the {obj} into it", "pull out the drawer and place the {obj} in there"),
        ("the {obj} should be stored away in the drawer, which you must open first",
         "pull the cabinet drawer out and tuck the {obj} inside it"),
    ),
}


def _object_words(name: str, tier: int, rng: np.random.Generator) -> str:
    color, shape = name.split("_")
    if tier >= 4:
        color = COLOR_SYNONYMS[color][rng.integers(3)]
    if tier >= 3:
        shape = SHAPE_SYNONYMS[shape][rng.integers(3)]
    return f"{color} {shape}"


def paraphrase(task: str, level: int, rng: np.random.Generator, target: str | None = None,
               goal: str | None = None, direction: str | None = None) -> str:
    """A held-out paraphrase of the task at `level` (1..5); `rng` picks template and synonyms."""
    tiers = PARAPHRASES[task]
    template = tiers[level - 1][rng.integers(len(tiers[level - 1]))]
    fields: dict[str, str] = {}
    if target is not None:
        fields["obj"] = _object_words(target, level, rng)
    if task == "pick_place" and goal is not None:
        fields["plate"] = COLOR_SYNONYMS[goal][rng.integers(3)] if level >= 4 else goal
        fields["goal"] = PLATE_SYNONYMS[rng.integers(2)]
    if task == "place_in_container":
        fields["goal"] = BOX_SYNONYMS[rng.integers(2)]
    if task == "stack" and goal is not None:
        fields["base"] = _object_words(goal, level, rng)
    if task == "push" and direction is not None:
        fields["dir"] = direction if level < 4 else DIRECTION_SYNONYMS[direction][rng.integers(2)]
    return template.format(**fields)
