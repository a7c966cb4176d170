"""Metaworld (Farama, v3) tasks: the names, MT10 (the default set), one training instruction per task and three
held-out paraphrases per task for the language axis.

Task names are Metaworld's own (`pick-place-v3`); every one of the 50 is accepted, MT10 is the default.
"""

from __future__ import annotations

import numpy as np

MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")

# task -> (training instruction, three held-out paraphrases)
INSTRUCTIONS: dict[str, tuple[str, tuple[str, str, str]]] = {
    "assembly-v3": ("put the ring onto the peg", ("slide the ring down over the peg", "fit the ring on the post",
                                                 "place the nut over the peg")),
    "basketball-v3": ("dunk the ball into the basket", ("drop the ball through the hoop", "score the ball in the net",
                                                       "put the ball in the basket")),
    "bin-picking-v3": ("move the cube to the other bin", ("transfer the block into the second bin",
                                                         "carry the cube over to the other tray",
                                                         "relocate the block to the empty bin")),
    "box-close-v3": ("put the lid on the box", ("close the box with its lid", "cover the box",
                                               "place the cover onto the box")),
    "button-press-topdown-v3": ("press the button from the top", ("push the button down from above",
                                                                 "press down on the top button",
                                                                 "hit the button from overhead")),
    "button-press-topdown-wall-v3": ("press the button from the top behind the wall",
                                     ("push the button down from above past the wall",
                                      "press the top button beyond the wall", "hit the walled button from overhead")),
    "button-press-v3": ("press the button", ("push the button in", "hit the button", "press in the button")),
    "button-press-wall-v3": ("press the button behind the wall", ("push the button past the wall",
                                                                 "reach around the wall and press the button",
                                                                 "hit the button beyond the wall")),
    "coffee-button-v3": ("press the coffee machine button", ("push the button on the coffee maker",
                                                            "start the coffee machine", "hit the coffee button")),
    "coffee-pull-v3": ("pull the mug away from the coffee machine", ("take the cup out from the coffee maker",
                                                                    "slide the mug back from the machine",
                                                                    "draw the cup away from the coffee machine")),
    "coffee-push-v3": ("push the mug under the coffee machine", ("slide the cup beneath the coffee maker",
                                                                "move the mug into the coffee machine",
                                                                "shove the cup under the spout")),
    "dial-turn-v3": ("turn the dial", ("rotate the dial", "twist the knob", "spin the dial around")),
    "disassemble-v3": ("take the ring off the peg", ("lift the ring off the post", "remove the nut from the peg",
                                                    "pull the ring up off the peg")),
    "door-close-v3": ("close the door", ("shut the door", "push the door closed", "swing the door shut")),
    "door-lock-v3": ("lock the door", ("turn the door lock", "lock the door's latch", "secure the door lock")),
    "door-open-v3": ("open the door", ("pull the door open", "swing the door open", "open up the door")),
    "door-unlock-v3": ("unlock the door", ("turn the lock open", "release the door lock", "unlatch the door")),
    "hand-insert-v3": ("put the hand into the hole", ("insert the gripper into the hole",
                                                     "reach into the hole in the table", "move the hand down the hole")),
    "drawer-close-v3": ("close the drawer", ("push the drawer shut", "shut the drawer", "slide the drawer closed")),
    "drawer-open-v3": ("open the drawer", ("pull the drawer open", "slide the drawer out", "pull out the drawer")),
    "faucet-open-v3": ("turn the faucet on", ("open the tap", "rotate the faucet handle open", "turn on the tap")),
    "faucet-close-v3": ("turn the faucet off", ("close the tap", "rotate the faucet handle shut", "turn off the tap")),
    "hammer-v3": ("hammer the nail in", ("drive the nail with the hammer", "pound the nail in using the hammer",
                                        "use the hammer on the nail")),
    "handle-press-side-v3": ("press the handle down from the side", ("push the side handle down",
                                                                    "press down the handle sideways",
                                                                    "lower the handle from the side")),
    "handle-press-v3": ("press the handle down", ("push the handle down", "press down on the handle",
                                                 "lower the handle")),
    "handle-pull-side-v3": ("pull the handle up from the side", ("lift the side handle up",
                                                                "raise the handle sideways",
                                                                "pull up the handle from the side")),
    "handle-pull-v3": ("pull the handle up", ("lift the handle", "raise the handle", "pull up on the handle")),
    "lever-pull-v3": ("pull the lever up", ("lift the lever", "raise the lever", "pull up on the lever")),
    "pick-place-wall-v3": ("pick up the puck and place it behind the wall", ("move the puck past the wall",
                                                                            "lift the puck over the wall to the goal",
                                                                            "carry the puck beyond the wall")),
    "pick-out-of-hole-v3": ("pick the peg out of the hole", ("lift the peg from the hole",
                                                            "pull the peg up out of the hole",
                                                            "take the peg out of the hole")),
    "pick-place-v3": ("pick up the puck and place it at the goal", ("move the puck to the target spot",
                                                                   "lift the puck and put it on the goal",
                                                                   "carry the puck to the goal")),
    "plate-slide-v3": ("slide the plate into the goal", ("push the plate into the net", "slide the puck into the goal",
                                                        "shove the plate into the target")),
    "plate-slide-side-v3": ("slide the plate sideways into the goal", ("push the plate into the side net",
                                                                      "slide the puck sideways into the goal",
                                                                      "shove the plate to the side target")),
    "plate-slide-back-v3": ("slide the plate back out of the goal", ("pull the plate back from the net",
                                                                    "slide the puck back out of the goal",
                                                                    "draw the plate out of the target")),
    "plate-slide-back-side-v3": ("slide the plate back sideways out of the goal",
                                 ("pull the plate sideways out of the net", "slide the puck back out to the side",
                                  "draw the plate out of the side goal")),
    "peg-insert-side-v3": ("insert the peg into the hole from the side", ("push the peg sideways into the hole",
                                                                         "slide the peg into the side hole",
                                                                         "fit the peg into the hole")),
    "peg-unplug-side-v3": ("unplug the peg from the side", ("pull the peg out sideways", "remove the plugged peg",
                                                           "slide the peg out of its socket")),
    "soccer-v3": ("kick the ball into the goal", ("push the ball into the net", "score the ball in the goal",
                                                 "roll the ball into the goal")),
    "stick-push-v3": ("use the stick to push the bottle", ("push the bottle with the stick",
                                                          "grab the stick and shove the bottle",
                                                          "move the bottle using the stick")),
    "stick-pull-v3": ("use the stick to pull the bottle", ("pull the bottle with the stick",
                                                          "grab the stick and drag the bottle",
                                                          "bring the bottle over using the stick")),
    "push-v3": ("push the puck to the goal", ("slide the puck to the target", "shove the puck onto the goal",
                                             "move the puck to the goal by pushing")),
    "push-wall-v3": ("push the puck past the wall to the goal", ("slide the puck around the wall",
                                                                "shove the puck beyond the wall",
                                                                "move the puck to the goal behind the wall")),
    "push-back-v3": ("push the puck back to the goal", ("slide the puck backwards to the target",
                                                       "pull the puck back onto the goal",
                                                       "move the puck back to the goal")),
    "reach-v3": ("reach the goal position", ("move the gripper to the target", "put the hand at the goal",
                                            "go to the target point")),
    "reach-wall-v3": ("reach the goal behind the wall", ("move the gripper past the wall to the target",
                                                        "put the hand at the goal beyond the wall",
                                                        "reach over the wall to the target")),
    "shelf-place-v3": ("place the puck on the shelf", ("put the puck onto the shelf", "set the block on the shelf",
                                                      "move the puck up to the shelf")),
    "sweep-into-v3": ("sweep the puck into the hole", ("push the puck into the hole", "brush the puck into the hole",
                                                      "slide the puck into the opening")),
    "sweep-v3": ("sweep the puck off the table", ("push the puck off the edge", "brush the puck off the table",
                                                 "slide the puck over the edge")),
    "window-open-v3": ("open the window", ("slide the window open", "push the window open", "open up the window")),
    "window-close-v3": ("close the window", ("slide the window shut", "push the window closed", "shut the window")),
}

ALL_TASKS = tuple(sorted(INSTRUCTIONS))
TRAIN_INSTRUCTIONS = {t: (v[0],) for t, v in INSTRUCTIONS.items()}

# level -> sentence frames around a paraphrase; the rewording grows with the level (level 5 is indirect)
_FRAMES = {1: ("{p}",), 2: ("please {p}", "{p}, please"), 3: ("can you {p}?", "I need you to {p}"),
           4: ("robot, {p} now", "your job: {p}"), 5: ("the scene is set; what I want is for you to {p}",
                                                      "before anything else, {p} and then stop")}


def check_task(task: str) -> None:
    if task not in INSTRUCTIONS:
        raise KeyError(f"task: unknown Metaworld task {task!r}; choose from {list(ALL_TASKS)}")


def instruction(task: str) -> str:
    check_task(task)
    return INSTRUCTIONS[task][0]


def paraphrase(task: str, level: int, rng: np.random.Generator) -> str:
    """A held-out rewording of the task's instruction; levels 1..5 reword more (never the training sentence)."""
    check_task(task)
    paras = INSTRUCTIONS[task][1]
    p = paras[int(rng.integers(len(paras)))] if level >= 2 else paras[0]
    frames = _FRAMES[int(level)]
    return frames[int(rng.integers(len(frames)))].format(p=p)
