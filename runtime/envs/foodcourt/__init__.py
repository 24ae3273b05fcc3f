"""The Robot Food Court of the paper (section 4.2, appendix C; a Unity scene there) re-created on a grid
in numpy: batched episodes (`FoodCourtBatch`), a scripted expert for any task of its vocabulary, one
episode as a gymnasium env (`FoodCourtEnv`, ``kpr/FoodCourt-v0``) and the study's adapter.

Court: ``GRID`` x ``GRID`` = 8 x 8 cells of ``image_size / 8`` pixels, (row, col) from the top left::

        0  1  2  3  4  5  6  7
    0   H  H  H  H  H  H  H  H      header: the instructed stall and table numbers
    1   #  S1 #  S2 #  S3 #  #      food stalls 1-3 in the top wall
    2   #  .  .  .  .  .  .  S4     food stall 4 in the right wall
    3   #  .  T1 .  T2 .  T5 #
    4   R  .  .  .  .  .  .  #      R: the tray return, in the left wall
    5   #  .  T3 .  T4 .  T6 #
    6   #  .  .  .  .  .  .  #
    7   #  #  #  #  #  #  #  #

Stall i and table j always sit at the cells above (`STALL_CELLS`, `TABLE_CELLS`): a court of ``stalls``
stalls and ``tables`` tables (defaults 3 and 4) has S1..S``stalls`` and T1..T``tables``; the other stall
cells are wall, the other table cells floor. A customer sits at every table. Each episode draws the
instructed stall x and table y (uniformly, or fixed by ``reset(options={"stall": x, "table": y})``,
1-based) and the robot's start: a floor cell and heading (N, E, S, W) that faces no stall, table or tray
return (so every ``arrive`` needs a move), uniformly among those poses.

Actions (`kprlang.vocab.FOODCOURT` order): FORWARD / BACKWARD move one cell along / against the heading
when that cell is floor (else the robot stays); TURN_LEFT / TURN_RIGHT turn 90 degrees; PICK_UP /
PUT_DOWN act on the place the robot faces; NOOP.

Items: food (it remembers the stall that made it) and the used tray. The hands hold one item or none;
every stall top and table top holds one item or none. PICK_UP with empty hands takes the item on the
faced stall or table top; a stall with an empty top gives fresh food of its own. PUT_DOWN puts the held
item on the faced stall or table if its top is empty, or into the tray return (food there is discarded,
the tray returned). Food of stall x put on table y makes its customer eat (once an episode): for the
next ``eat_steps`` steps the food cannot be taken; at the end of the last of them it becomes the used
tray, on table y. Any other PICK_UP or PUT_DOWN (empty or full hands, facing the floor, a wall, an empty
table, an occupied top, the tray return for a pick-up, the customer eating) is ``invalid`` and changes
nothing. Stages (the paper): 1 food from stall x picked up, 2 delivered to table y, 3 eaten and the
used tray picked up from table y, 4 the tray put in the tray return, which is ``complete``.

Events of a step (`StepEvents`, one flag each; `kprlang.vocab` documents them for the checker), with
places ``stall`` / ``table`` (the instructed stall x / table y), ``other_stall`` / ``other_table`` (any
other) and ``tray_return``, and items ``food`` (made at the instructed stall x), ``other_food`` (made at
any other stall) and ``tray``: ``arrive(place)``: the robot now faces such a place and did not face one
before the step; ``pickup(item, place)``, ``putdown(item, place)``: the item carried and where it was
taken or left (so stage 2, ``putdown(food, table)``, is exactly the serving of table y: food of another
stall on table y is ``putdown(other_food, table)``, and food of another stall left on stall x and taken
again is ``pickup(other_food, stall)``); ``complete``; ``invalid``. Every
event but ``invalid`` fires only the first time in an episode for its arguments (one of each
``(item, place)``), so no reward can be farmed by picking up and putting down again; ``invalid`` fires
every time. An event term that leaves an argument out matches every value of it.

Reward: the task's `kprlang.ir.Reward` compiled over those events (`runtime.envs.rewards`), its constant
paid every live step. The main task `MAIN_REWARD` pays +10 per stage, +20 for ``complete``, -5 per
invalid action and -0.1 per step.

Termination: when the task is done (`task_goal`): a reward with a positive ``complete`` term is done when
``complete`` fires; any other when every event term with a positive coefficient has fired at least once
in the episode (T1 ``10*arrive(stall) - 0.1`` ends on arriving at stall x). A reward with no positive
event term is never done. Truncation after ``max_steps`` steps. ``info["success"]``: terminated.

Observation: uint8 ``(3, S, S)`` RGB, channels first, ``S = image_size``: a static background (walls,
floor, tray return, the header's stall and table icons) with the dynamic cells painted over it from a
sprite bank built once per layout and size (`runtime.envs.foodcourt.render.Art`): every stall (its colour, awning and number; the
item on its top), every table (number, customer, red shirt waiting, green eating; the item on it), the
robot (blue body, a yellow bar on its heading side, the held item in its middle), and in the header
the instructed stall and table numbers (white 3x5 digits, `GLYPHS`, scaled). Food is drawn in the
colour of the stall that made it, the used tray near white.

Expert (`FoodCourtBatch.expert_actions`): a planner for the batch's own reward (`runtime.envs.foodcourt.expert.Planner`): breadth-
first search over abstract worlds (what the hands hold, the items on stall x, table y, the other stalls
and tables, whether the customer was served, which relevant events have fired) with macro steps "face
place P, then PICK_UP / PUT_DOWN" (or only face it, for ``arrive``), for the fewest macros that fire an
event of every goal term without firing a negative-coefficient event (if none exists, without that
restriction); among the first macros of such plans the nearest place wins. Navigation: breadth-first
search over (cell, heading) (`Layout.nav`) avoiding the poses that would fire a negative ``arrive``.
While the customer eats, the expert navigates to table y and waits (NOOP) facing it.

The package, one module a concept: `court` (constants, actions, item codes, events, the rewards' masks),
`layout`, `render`, `batch` (the env), `expert` (the planner) and `adapter`.
"""

from __future__ import annotations

from runtime.envs.foodcourt.adapter import FoodCourtAdapter, FoodCourtEnv
from runtime.envs.foodcourt.batch import FoodCourtBatch
from runtime.envs.foodcourt.court import MAIN_REWARD, term_masks
from runtime.envs.foodcourt.layout import Layout

__all__ = ["MAIN_REWARD", "FoodCourtAdapter", "FoodCourtBatch", "FoodCourtEnv", "Layout", "term_masks"]
