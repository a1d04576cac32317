"""Named task suites, their categories, and task-name validation.

MW-24 mirrors the paper's RoboCasa-24 table (appendix, per-task results) category by category,
with the same number of tasks in each of the seven categories:

| category       | RoboCasa-24 (paper)                                  | MW-24 (MetaWorld v3)                       |
|----------------|------------------------------------------------------|--------------------------------------------|
| pick-and-place | 8 PnP* tasks                                         | pick-place, pick-place-wall, bin-picking,  |
|                |                                                      | shelf-place, basketball, pick-out-of-hole, |
|                |                                                      | box-close, disassemble                     |
| doors          | Open/Close Single/Double Door                        | door-open, door-close, window-open,        |
|                |                                                      | window-close                               |
| drawers        | OpenDrawer, CloseDrawer                              | drawer-open, drawer-close                  |
| knobs          | TurnOnStove, TurnOffStove                            | dial-turn, door-lock                       |
| levers         | TurnOn/OffSinkFaucet, TurnSinkSpout                  | faucet-open, faucet-close, lever-pull      |
| buttons        | CoffeePressButton, TurnOn/OffMicrowave               | coffee-button, button-press,               |
|                |                                                      | button-press-topdown                       |
| insertion      | CoffeeServeMug, CoffeeSetupMug                       | peg-insert-side, assembly                  |

The contact-sensitive subset is buttons + insertion, as in the paper ("The contact-sensitive
average combines Pressing Buttons and Insertion"). Averages are task-weighted, as the paper's
Average row is (it equals the mean over the 24 per-task rates).

Task names: MetaWorld tasks by their v3 name (`drawer-open-v3`), RoboCasa tasks as
`robocasa/<EnvName>`, LIBERO tasks as `<libero suite>/<task name>` (e.g. `libero_10/KITCHEN_...`).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from dataclasses import dataclass, field

from robot_dift.sim.instructions import METAWORLD_TASKS

CATEGORIES: tuple[str, ...] = (
    "pick-and-place",
    "doors",
    "drawers",
    "knobs",
    "levers",
    "buttons",
    "insertion",
)
CONTACT_SENSITIVE_CATEGORIES: tuple[str, ...] = ("buttons", "insertion")
OTHER_CATEGORY = "other"


@dataclass(frozen=True)
class Suite:
    """An ordered set of tasks grouped into categories (category -> tasks, in table order)."""

    name: str
    description: str
    backend: str  # "metaworld" | "robocasa" | "libero"
    categories: dict[str, tuple[str, ...]]
    contact_sensitive: tuple[str, ...] = field(default=CONTACT_SENSITIVE_CATEGORIES)

    def __post_init__(self) -> None:
        tasks = [t for group in self.categories.values() for t in group]
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"suite {self.name!r} lists a task twice: {tasks}")
        for cat in self.contact_sensitive:
            if cat not in self.categories:
                raise ValueError(
                    f"suite {self.name!r}: contact-sensitive category {cat!r} not in {list(self.categories)}"
                )

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(t for group in self.categories.values() for t in group)

    @property
    def contact_sensitive_tasks(self) -> tuple[str, ...]:
        return tuple(t for cat in self.contact_sensitive for t in self.categories[cat])


MW24_CATEGORIES: dict[str, tuple[str, ...]] = {
    "pick-and-place": (
        "pick-place-v3",
        "pick-place-wall-v3",
        "bin-picking-v3",
        "shelf-place-v3",
        "basketball-v3",
        "pick-out-of-hole-v3",
        "box-close-v3",
        "disassemble-v3",
    ),
    "doors": ("door-open-v3", "door-close-v3", "window-open-v3", "window-close-v3"),
    "drawers": ("drawer-open-v3", "drawer-close-v3"),
    "knobs": ("dial-turn-v3", "door-lock-v3"),
    "levers": ("faucet-open-v3", "faucet-close-v3", "lever-pull-v3"),
    "buttons": ("coffee-button-v3", "button-press-v3", "button-press-topdown-v3"),
    "insertion": ("peg-insert-side-v3", "assembly-v3"),
}

ROBOCASA24_CATEGORIES: dict[str, tuple[str, ...]] = {
    "pick-and-place": tuple(
        f"robocasa/{name}"
        for name in (
            "PnPCabToCounter",
            "PnPCounterToCab",
            "PnPCounterToMicrowave",
            "PnPCounterToSink",
            "PnPCounterToStove",
            "PnPMicrowaveToCounter",
            "PnPSinkToCounter",
            "PnPStoveToCounter",
        )
    ),
    "doors": tuple(
        f"robocasa/{n}" for n in ("OpenSingleDoor", "OpenDoubleDoor", "CloseDoubleDoor", "CloseSingleDoor")
    ),
    "drawers": ("robocasa/OpenDrawer", "robocasa/CloseDrawer"),
    "knobs": ("robocasa/TurnOnStove", "robocasa/TurnOffStove"),
    "levers": ("robocasa/TurnOnSinkFaucet", "robocasa/TurnOffSinkFaucet", "robocasa/TurnSinkSpout"),
    "buttons": ("robocasa/CoffeePressButton", "robocasa/TurnOnMicrowave", "robocasa/TurnOffMicrowave"),
    "insertion": ("robocasa/CoffeeServeMug", "robocasa/CoffeeSetupMug"),
}

# LIBERO-10 (libero/libero/benchmark/libero_suite_task_map.py, "libero_10"), in benchmark order.
LIBERO10_TASKS: tuple[str, ...] = tuple(
    f"libero_10/{name}"
    for name in (
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
        "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
        "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
        "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
        "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
    )
)

SUITES: dict[str, Suite] = {
    s.name: s
    for s in (
        Suite(
            "mw-24",
            "24 MetaWorld v3 tasks in the seven RoboCasa-24 categories of the paper",
            "metaworld",
            MW24_CATEGORIES,
        ),
        Suite(
            "mw-24-contact",
            "the contact-sensitive subset of MW-24 (buttons + insertion)",
            "metaworld",
            {c: MW24_CATEGORIES[c] for c in CONTACT_SENSITIVE_CATEGORIES},
        ),
        Suite(
            "mw-cpu",
            "a 3-task MetaWorld suite for CPU runs: one coarse task, one button, one insertion",
            "metaworld",
            {
                "drawers": ("drawer-open-v3",),
                "buttons": ("button-press-topdown-v3",),
                "insertion": ("peg-insert-side-v3",),
            },
        ),
        Suite(
            "mw-50",
            "all 50 MetaWorld v3 tasks (MW-24 categories where they apply, the rest as 'other')",
            "metaworld",
            {
                **MW24_CATEGORIES,
                OTHER_CATEGORY: tuple(
                    t for t in METAWORLD_TASKS if all(t not in g for g in MW24_CATEGORIES.values())
                ),
            },
        ),
        Suite(
            "robocasa-24",
            "the paper's 24-task RoboCasa subset (needs robocasa and its kitchen assets)",
            "robocasa",
            ROBOCASA24_CATEGORIES,
        ),
        Suite(
            "libero-10",
            "LIBERO-10 / LIBERO-Long (needs libero and its assets)",
            "libero",
            {"libero-10": LIBERO10_TASKS},
            contact_sensitive=(),
        ),
    )
}
DEFAULT_SUITE = "mw-cpu"


def _did_you_mean(name: str, choices: Iterable[str]) -> str:
    choices = list(choices)
    close = difflib.get_close_matches(name, choices, n=3, cutoff=0.5)
    hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    return f"{hint} Valid: {', '.join(choices)}"


def get_suite(name: str) -> Suite:
    """The suite called `name`; ValueError with close matches and the valid names otherwise."""
    try:
        return SUITES[name]
    except KeyError:
        raise ValueError(f"unknown suite {name!r}.{_did_you_mean(name, SUITES)}") from None


def backend_of(task: str) -> str:
    """Which simulator runs `task`: 'metaworld', 'robocasa' or 'libero' (by the naming scheme above)."""
    if task.startswith("robocasa/"):
        return "robocasa"
    if task.startswith("libero_"):
        return "libero"
    return "metaworld"


def check_task(task: str) -> str:
    """Validate a task name; ValueError with close matches and the valid names otherwise.

    MetaWorld names are checked against the 50 v3 tasks. RoboCasa and LIBERO names are checked
    for their form here and against the installed package when their environment is built.
    """
    backend = backend_of(task)
    if backend == "metaworld":
        if task not in METAWORLD_TASKS:
            raise ValueError(f"unknown MetaWorld task {task!r}.{_did_you_mean(task, METAWORLD_TASKS)}")
    elif task.count("/") != 1 or not task.split("/", 1)[1]:
        raise ValueError(
            f"malformed {backend} task {task!r}; expected '<prefix>/<task name>', e.g. {_example(backend)!r}"
        )
    return task


def _example(backend: str) -> str:
    return ROBOCASA24_CATEGORIES["drawers"][0] if backend == "robocasa" else LIBERO10_TASKS[0]


def resolve_tasks(suite: str | None = None, tasks: str | Iterable[str] | None = None) -> list[str]:
    """The task list for `--suite NAME` or `--tasks a-v3,b-v3` (exactly one of them)."""
    if (suite is None) == (tasks is None):
        raise ValueError("give exactly one of a suite name or a task list")
    if suite is not None:
        return list(get_suite(suite).tasks)
    if isinstance(tasks, str):
        tasks = [t.strip() for t in tasks.split(",") if t.strip()]
    tasks = list(tasks or [])
    if not tasks:
        raise ValueError("the task list is empty")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"the task list repeats a task: {tasks}")
    return [check_task(t) for t in tasks]


def task_category(task: str) -> str:
    """The category a task is reported under (MW-24, RoboCasa-24, LIBERO-10), else 'other'."""
    for suite in (SUITES["mw-24"], SUITES["robocasa-24"], SUITES["libero-10"]):
        for cat, group in suite.categories.items():
            if task in group:
                return cat
    return OTHER_CATEGORY
