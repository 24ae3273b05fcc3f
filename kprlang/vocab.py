"""Environment vocabularies: what a .kpr file may say about each environment, as plain data.

The checker validates `env` declarations, reward events and experiment settings against these tables
without importing any environment; the runtime's adapters are tested against the same tables (the
gymnasium id, the action count and meanings, the events they emit). `kprlang.registry.ENVIRONMENTS`
collects them by name.
"""

from __future__ import annotations

from typing import Literal, Union

from pydantic import BaseModel, ConfigDict

Scalar = Union[bool, int, float, str]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True)


class Param(_Frozen):
    """A typed setting: ``type`` is a scalar type, or ``choice`` with ``values``; ``list`` settings hold
    ``item`` values."""

    name: str
    type: Literal["int", "float", "str", "bool", "choice"]
    default: Scalar | tuple[Scalar, ...] | None = None
    values: tuple[Scalar, ...] = ()
    min: float | None = None
    max: float | None = None
    is_list: bool = False
    min_items: int = 0
    """For a list setting: the fewest values it may hold (``attacks = []`` would leave a study nothing to run)."""
    not_values: dict[str, str] = {}
    """Names a user may reach for that are not ``values``, each with the hint that says what to write
    instead (``kpr_no_state`` is a row ``kpr`` runs, not a name to list)."""
    doc: str = ""


class EventArg(_Frozen):
    name: str
    values: tuple[Scalar, ...]
    """The values this environment can produce. A value outside them is legal (the adapter may grow)
    but the event can then never fire, which the checker reports."""
    type: Literal["str", "int"] = "str"
    any_value: bool = False
    """Whether any value of ``type`` may occur (``values`` then lists none): an event a file or a package
    declares with ``n: int``; the checker reports no value of it as never firing."""


class EventSig(_Frozen):
    name: str
    args: tuple[EventArg, ...] = ()
    kind: Literal["flag", "value"] = "flag"
    """``flag``: 1 on the step the event happens, else 0. ``value``: a magnitude (e.g. the score change)."""
    positional: bool = False
    """Whether the (single) argument may be given without its name, as in ``points(30)``."""
    doc: str = ""

    def arg(self, name: str) -> EventArg | None:
        return next((a for a in self.args if a.name == name), None)


class EnvVocab(_Frozen):
    name: str
    gym_id: str
    action_meanings: tuple[str, ...]
    events: tuple[EventSig, ...]
    params: tuple[Param, ...]
    default_learner: str
    eps: float
    eps_sweep: tuple[float, ...]
    attacks: tuple[str, ...]
    paper_episodes: int
    doc: str = ""
    experts: bool = False
    """Whether the runtime has a scripted expert for every task reward (what `train(dqn, init = bc)` clones)."""
    observation: Literal["vector", "image", "grid"] | None = None
    """What an observation is, for an environment from outside the package (a file's `env` declaration or
    a `kprlang.environments` entry point): ``vector`` (a flat Box), ``image`` (channel-first frames),
    ``grid``; the runtime picks its network and budget family by it. None for the built-in ones."""
    failure_modes: tuple[tuple[str, str], ...] = ()
    """Named ways an episode can go wrong that the report counts beside the return, as (name, what it
    means) pairs, e.g. the food court's delivery to the wrong table (figure 3); the runtime's adapter
    flags them per episode."""
    entry: str | None = None
    """``module:Class`` of an environment from outside the package, instantiated with the env's settings
    (the module is imported from the .kpr file's folder, like `rule(...)`); None: ``gym_id`` is made."""

    @property
    def n_actions(self) -> int:
        return len(self.action_meanings)

    def event(self, name: str) -> EventSig | None:
        return next((e for e in self.events if e.name == name), None)

    def param(self, name: str) -> Param | None:
        return next((p for p in self.params if p.name == name), None)

    def failure_mode(self, name: str) -> str:
        """What failure mode ``name`` means (the name itself when the vocabulary does not say)."""
        return dict(self.failure_modes).get(name, name)


# ---------------------------------------------------------------------------------------------------
# Goal-finding gridworld (appendix A)

GOALGRID_COLORS = ("orange", "blue", "green", "purple")
GOALGRID_SHAPES = ("star", "diamond", "circle", "square")
GOALGRID_LETTERS = ("T", "O", "A", "X")

GOALGRID = EnvVocab(
    name="goalgrid",
    gym_id="kpr/GoalGrid-v0",
    action_meanings=("UP", "DOWN", "LEFT", "RIGHT"),
    events=(
        EventSig(
            name="reach",
            args=(
                EventArg(name="color", values=GOALGRID_COLORS),
                EventArg(name="shape", values=GOALGRID_SHAPES),
                EventArg(name="letter", values=GOALGRID_LETTERS),
            ),
            doc="the agent steps onto an object with these attributes (unnamed ones: any); the episode ends",
        ),
    ),
    params=(
        Param(name="size", type="int", default=7, min=4, max=32, doc="side of the square grid"),
        Param(name="max_steps", type="int", default=30, min=1, max=10_000, doc="episode length limit"),
    ),
    default_learner="dqn",
    eps=0.01,
    eps_sweep=(0.005, 0.01, 0.02, 0.05),
    attacks=("fgsm", "pgd", "jitter", "square"),
    paper_episodes=1000,
    doc="7x7 grid, one target and one obstacle, each object a color, a shape and a letter",
)

# ---------------------------------------------------------------------------------------------------
# Atari (appendix B) through ale-py (`runtime.envs.atari`). Scores from the games' manuals, as listed in
# DESIGN.md; the RAM events are documented with their measurements in `runtime.envs.atari_events`.

_ATARI_FULL_ACTIONS = (
    "NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPRIGHT", "UPLEFT", "DOWNRIGHT", "DOWNLEFT",
    "UPFIRE", "RIGHTFIRE", "LEFTFIRE", "DOWNFIRE", "UPRIGHTFIRE", "UPLEFTFIRE", "DOWNRIGHTFIRE",
    "DOWNLEFTFIRE",
)  # fmt: skip

_ATARI_PARAMS = (
    Param(name="frame_skip", type="int", default=4, min=1, max=16,
          doc="emulator frames per agent step (the paper's 10M frames are 2.5M agent steps at 4)"),
    Param(name="frame_stack", type="int", default=4, min=1, max=16, doc="frames stacked in an observation"),
    Param(name="screen_size", type="int", default=84, min=32, max=210, doc="side of the grey observation"),
    Param(name="repeat_action_probability", type="float", default=0.25, min=0.0, max=1.0,
          doc="sticky actions (Machado et al., 2018): 0.25 is the -v5 protocol; CleanRL's NoFrameskip-v4 is 0"),
    Param(name="max_episode_frames", type="int", default=108_000, min=1,
          doc="emulator frames after which a game is truncated (108,000: 30 minutes)"),
    Param(name="noop_max", type="int", default=30, min=1, max=1000, doc="random NOOP frames at a reset: 1..noop_max"),
)

_ATARI_EVENTS = (
    EventSig(name="score", kind="value", doc="the game's score change on this step"),
    EventSig(name="points", args=(EventArg(name="n", values=(), type="int"),), kind="value", positional=True,
             doc="how many of the step's frames scored exactly n (each emulator frame's score change is "
                 "matched, so two hits in one step pay both; two in one frame sum and match neither)"),
    EventSig(name="life_lost", doc="the player lost a life on this step"),
)


def _atari(name: str, game: str, actions: tuple[str, ...], points: tuple[int, ...], eps: float,
           events: tuple[EventSig, ...] = (), doc: str = "", points_doc: str = "", lives_doc: str = "") -> EnvVocab:
    score, by_points, life = _ATARI_EVENTS
    by_points = by_points.model_copy(update={"args": (EventArg(name="n", values=points, type="int"),),
                                             "doc": f"{by_points.doc}; {points_doc}"})
    life = life.model_copy(update={"doc": f"{life.doc}; {lives_doc}"})
    return EnvVocab(
        name=name,
        gym_id=f"ALE/{game}-v5",
        action_meanings=actions,
        events=(score, by_points, life, *events),
        params=_ATARI_PARAMS,
        default_learner="ppo",
        eps=eps,
        eps_sweep=tuple(sorted({eps / 2, eps, 2 * eps, 5 * eps})),
        attacks=("fgsm", "pgd", "jitter", "square"),
        paper_episodes=70,
        doc=f"Atari {game} through ale-py, 4 stacked 84x84 grey frames{doc}",
    )


ROADRUNNER = _atari(
    "roadrunner", "RoadRunner", _ATARI_FULL_ACTIONS, (100,), 0.002,
    events=(EventSig(name="seed_eaten", kind="value",
                     doc="bird-seed piles the Road Runner ate on this step (RAM byte 50, reloaded on every pile; "
                         "the score cannot tell them apart: see points)"),),
    points_doc="Road Runner pays every score 100 a frame from a debt counter (RAM byte 54: a streak's j-th seed "
               "pile owes 100 j up to 1000, a coyote hit 1000), so each scoring frame is 100 and points(n) "
               "identifies nothing: use seed_eaten",
    lives_doc="a life is lost to a truck on the road, to the coyote catching the bird, and on level 2 to rock "
              "columns scrolling in (observed over 40,000 frames), not only to cars",
)
RIVERRAID = _atari(
    "riverraid", "Riverraid", _ATARI_FULL_ACTIONS, (30, 60, 80, 100, 500), 0.01,
    events=(EventSig(name="refuel",
                     doc="the jet's fuel gauge (RAM byte 55) rose on this step while it flies: it is over a fuel "
                         "depot (which scores nothing; points(80) is for shooting one); the refill after a crash "
                         "is not a refuel"),),
    points_doc="measured over 25,000 frames: tanker 30, helicopter 60, depot 80 and bridge 500 seen, never two "
               "in one frame; one step held two scoring frames, which the step's sum would have misread",
    lives_doc="a life is lost by crashing into the riverbank, a bridge or an enemy craft, or by running out of "
              "fuel; ale-py reports it about 80 frames after the crash",
)
SPACEINVADERS = _atari(
    "spaceinvaders",
    "SpaceInvaders",
    ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"),
    (5, 10, 15, 20, 25, 30, 200),
    0.002,
    points_doc="rows 5..30 from the bottom, the mothership 200; measured over 32,000 frames: never two in a "
               "frame or a step",
    lives_doc="a life is lost to an alien's shot (and the game ends if the invaders land)",
)

# ---------------------------------------------------------------------------------------------------
# Robot Food Court (appendix C), re-created in Python.

FOODCOURT_PLACES = ("stall", "table", "tray_return", "other_stall", "other_table")
"""``stall`` and ``table`` are the instructed stall x and table x; ``other_stall`` and ``other_table`` any
other one (figure 3's failure, food taken from or brought to the wrong table, is ``other_table``)."""
FOODCOURT_ITEMS = ("food", "other_food", "tray")
"""``food`` is food made at the instructed stall x (the food the customer at table x ordered), ``other_food``
food made at any other stall, ``tray`` the used tray (there is one: the customer at table x eats once).
The item is what is carried, the place where it is picked up or put down, so stage 2 of the main task,
``putdown(item=food, place=table)``, is the ordered food on the ordering customer's table and nothing else;
a term that leaves ``item`` out matches every item."""

FOODCOURT = EnvVocab(
    name="foodcourt",
    gym_id="kpr/FoodCourt-v0",
    failure_modes=(("wrong_table", "food taken from or put on a table other than the instructed one (figure 3)"),),
    action_meanings=("FORWARD", "BACKWARD", "TURN_LEFT", "TURN_RIGHT", "PICK_UP", "PUT_DOWN", "NOOP"),
    events=(
        EventSig(
            name="arrive",
            args=(EventArg(name="place", values=FOODCOURT_PLACES),),
            positional=True,
            doc="the first time in the episode the robot stands facing the place (`stall`, `table`: the "
                "instructed one; `other_stall`, `other_table`: any other)",
        ),
        EventSig(
            name="pickup",
            args=(EventArg(name="item", values=FOODCOURT_ITEMS), EventArg(name="place", values=FOODCOURT_PLACES)),
            doc="the first time in the episode the robot picks up the item at the place it faces (`food`: "
                "made at the instructed stall; `other_food`: made at any other; `tray`: the used tray)",
        ),
        EventSig(
            name="putdown",
            args=(EventArg(name="item", values=FOODCOURT_ITEMS), EventArg(name="place", values=FOODCOURT_PLACES)),
            doc="the first time in the episode the robot puts the item it holds down at the place it faces "
                "(`food`: made at the instructed stall; `other_food`: made at any other; `tray`: the used tray)",
        ),
        EventSig(name="invalid", doc="every pick-up or put-down on something that does not afford it (empty "
                                     "hands, full hands, the floor, a customer eating)"),
        EventSig(name="complete", doc="the four stages done in order (food from stall x delivered to table x, "
                                      "eaten, its tray at the tray return); the episode ends"),
    ),
    params=(
        Param(name="max_steps", type="int", default=1000, min=1, max=100_000),
        Param(name="image_size", type="int", default=128, min=64, max=256,
              doc="side of the RGB observation (the paper: 128)"),
        Param(name="stalls", type="int", default=3, min=1, max=4),
        Param(name="tables", type="int", default=4, min=1, max=6),
        Param(name="eat_steps", type="int", default=10, min=1, max=200,
              doc="steps a served customer eats before the used tray can be taken"),
    ),
    default_learner="dqn",
    eps=0.002,
    eps_sweep=(0.001, 0.002, 0.004, 0.01),
    attacks=("fgsm", "pgd", "square"),
    paper_episodes=50,
    doc="a serving robot: food from stall x to table x, then the used tray to the tray return",
    experts=True,
)
