"""A natural-language instruction for each of the 50 MetaWorld v3 tasks.

MetaWorld ships no language; these are written from each task's success condition (see the
`evaluate_state` of `metaworld/envs/sawyer_*_v3.py`), in the imperative style of LIBERO and
RoboCasa instructions. They are distinct, so an instruction identifies its task
(`task_of_instruction`). Kept free of heavy imports so suites and data code can use them.
"""

from __future__ import annotations

METAWORLD_INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the ring by its handle and fit it down over the peg",
    "basketball-v3": "pick up the ball and drop it through the basketball hoop",
    "bin-picking-v3": "pick up the cube from the left bin and place it in the right bin",
    "box-close-v3": "pick up the lid and put it on the box to close it",
    "button-press-topdown-v3": "press the button down from above",
    "button-press-topdown-wall-v3": "reach over the wall and press the button down from above",
    "button-press-v3": "push the button on the front of the box",
    "button-press-wall-v3": "reach around the wall and push the button on the front of the box",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug out from under the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine spout",
    "dial-turn-v3": "turn the dial a quarter turn",
    "disassemble-v3": "pick the ring up and lift it off the peg",
    "door-close-v3": "push the door closed",
    "door-lock-v3": "turn the lock on the door down to lock it",
    "door-open-v3": "pull the door open by its handle",
    "door-unlock-v3": "turn the lock on the door up to unlock it",
    "hand-insert-v3": "slide the block into the hole in the table",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open by its handle",
    "faucet-open-v3": "turn the faucet handle to the left to open it",
    "faucet-close-v3": "turn the faucet handle to the right to close it",
    "hammer-v3": "pick up the hammer and hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck, lift it over the wall and place it at the goal",
    "pick-out-of-hole-v3": "pick the peg out of the hole and lift it to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate forward into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate back out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways back out of the cabinet",
    "peg-insert-side-v3": "pick up the peg and insert it sideways into the hole in the block",
    "peg-unplug-side-v3": "pull the peg sideways out of the hole in the block",
    "soccer-v3": "push the ball into the soccer goal",
    "stick-push-v3": "grasp the stick and use it to push the bottle to the goal",
    "stick-pull-v3": "grasp the stick and use it to pull the bottle to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "push-back-v3": "pull the block back to the goal",
    "reach-v3": "move the gripper to the goal",
    "reach-wall-v3": "reach over the wall and move the gripper to the goal",
    "shelf-place-v3": "pick up the block and place it on the shelf",
    "sweep-into-v3": "sweep the block into the hole in the table",
    "sweep-v3": "sweep the block off the edge of the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}

METAWORLD_TASKS: tuple[str, ...] = tuple(METAWORLD_INSTRUCTIONS)

_TASK_OF_INSTRUCTION = {text: task for task, text in METAWORLD_INSTRUCTIONS.items()}
assert len(_TASK_OF_INSTRUCTION) == len(METAWORLD_INSTRUCTIONS), "instructions must be distinct"


def task_of_instruction(instruction: str) -> str:
    """The MetaWorld task an instruction belongs to; KeyError naming it if none does."""
    try:
        return _TASK_OF_INSTRUCTION[instruction]
    except KeyError:
        raise KeyError(f"no MetaWorld task has the instruction {instruction!r}") from None
