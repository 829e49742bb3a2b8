"""Prompt texts for the vision-language planner, built by pure functions from typed inputs.

They follow the structure of the paper's planner prompts (task structure and
horizon, action proposals, rollout ranking over a grid image, state
verification, recovery, and the non-prehensile video prompt P), worded for this
project. Each reply is asked for as JSON in the ``corl2026-v1`` schema the caller
passes to ``VLM.complete_json`` (which also shows the schema to the model).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from novaplan_core.backends.schemas import CONTACT_FINGERS, FAILURE_MAX_SCORE, FINISH_ACTION, SUCCESS_MIN_SCORE
from novaplan_core.errors import ConfigError
from novaplan_core.planning.postprocess import ConstraintContext
from novaplan_core.types import Proposal

URGENT_REMAINING_STEPS = 2
"""At or below this many remaining planning steps the proposal prompt asks for decisive actions."""
URGENT_NOTE = "Few steps are left: choose direct, decisive actions that finish the job."
PRECISE_NOTE = "There are steps to spare: favour careful, precise and safe actions over speed."

PLANNER_SYSTEM = (
    "You plan manipulation for a single right hand working on a tabletop seen by a fixed camera. You reason "
    "about the objects in the images and answer with one JSON object only."
)
RANKER_SYSTEM = "You judge imagined videos of manipulation actions for physical realism and task progress. JSON only."
VERIFIER_SYSTEM = "You check, from camera images, whether a manipulation step achieved what it set out to do. JSON only."
RECOVERY_SYSTEM = "You choose how to repair a failed manipulation step and describe the repair precisely. JSON only."
PUSH_ENTRY_SIDES = ("left", "right", "top", "bottom")
"""Image sides a pushing hand may enter from."""


def _need_text(name: str, value: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{name} must be a non-empty string, got {value!r}")
    return value.strip()


def _need_int(name: str, value: int, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ConfigError(f"{name} must be an int >= {lo}, got {value!r}")
    return value


def urgency_note(remaining_horizon: int) -> str:
    """The horizon-dependent note: decisive at ``URGENT_REMAINING_STEPS`` or fewer steps left, careful otherwise.

    Raises:
        ConfigError: remaining_horizon is not an int >= 1.
    """
    return URGENT_NOTE if _need_int("remaining_horizon", remaining_horizon, 1) <= URGENT_REMAINING_STEPS else PRECISE_NOTE


def format_history(history: Sequence[Proposal]) -> str:
    """Numbered steps taken so far ("none yet" when empty)."""
    if not history:
        return "none yet"
    return "\n".join(f"{i}. {p.action} [object: {p.track_object}]" for i, p in enumerate(history, 1))


def task_structure_prompt(goal: str, history: Sequence[Proposal], *, min_horizon: int, max_horizon: int) -> str:
    """Ask how the task decomposes, whether its steps are coupled, and how many steps remain.

    Image 1 is the current observation.

    Raises:
        ConfigError: empty goal or bounds not 1 <= min_horizon <= max_horizon.
    """
    goal = _need_text("goal", goal)
    if not 1 <= _need_int("min_horizon", min_horizon, 1) <= _need_int("max_horizon", max_horizon, 1):
        raise ConfigError(f"need 1 <= min_horizon <= max_horizon, got {min_horizon} and {max_horizon}")
    return f"""Work out the structure of this task before any action is planned.

GOAL: {goal}
STEPS TAKEN SO FAR:
{format_history(history)}
IMAGE 1: the scene as the camera sees it now.

1. Scene check (visual_analysis): list the objects that matter for the goal, which subtasks the image already
   shows as done (an object sitting exactly where the goal wants it counts as done), and which are still open.
2. Decomposition (subtasks): the open subtasks in a workable order; each has an index from 0, one sentence, and
   the object it ends up on or in (target_object).
3. Coupling (ordering_dependencies): for every pair of open subtasks, ask whether doing them in the other order
   would block, cover or undo one of them (a part that closes a slot, a block that must sit below another, a lid
   that hides what goes inside). Write each such dependency as one sentence. is_coupled is true exactly when
   this list is non-empty; coupling_reason says why, or why not.
4. Foresight (plan_in_advance_allowed): true when everything the plan depends on is visible now; false when a
   later step depends on something still hidden (inside a closed drawer, behind or under another object).
5. Horizon: the number of single-hand steps still needed; 0 only if the goal is already met. Use a value from
   {min_horizon} to {max_horizon} otherwise.

A coupled task that can be planned ahead is searched as a whole plan of that many steps before execution;
anything else is planned one step at a time from fresh observations. Explain your judgement in reasoning."""


def action_proposal_prompt(
    goal: str, n: int, history: Sequence[Proposal], constraint_context: ConstraintContext | None,
    remaining_horizon: int,
) -> str:
    """Ask for exactly ``n`` next macro-actions, each with the object to track.

    Image 1 is the current (observed or imagined) frame.

    Raises:
        ConfigError: empty goal, n < 1 or remaining_horizon < 1.
    """
    goal = _need_text("goal", goal)
    n = _need_int("n", n, 1)
    context = (constraint_context or ConstraintContext()).to_text()
    return f"""Study the scene and the steps taken so far, then propose EXACTLY {n} different next macro-actions.

GOAL: {goal}
STEPS TAKEN SO FAR:
{format_history(history)}
STEPS LEFT IN THE PLAN: {remaining_horizon}. {urgency_note(remaining_horizon)}
CONSTRAINT CONTEXT (from earlier steps; still binding):
{context}
IMAGE 1: the current scene.

A. Where things go and what gets in the way
   - Find the destination of every object the goal mentions (slot, container, stack position, surface).
   - Check whether any destinations overlap or whether one object's path runs through another's destination.
   - An object whose placement would cover or bridge the way into another object's destination must wait until
     that other object is in. Destinations deep inside or low in the structure are filled before shallow,
     high or peripheral ones.

B. What is finished and what is clutter
   - An object already sitting exactly where the goal wants it is a finished subtask: leave it alone unless it
     truly blocks a required path.
   - An object lying loose across a destination, or on top of something it does not belong on, is an obstacle
     and may need moving.

C. Order test for every pair of interacting objects X and Y
   - If X goes first, can Y still be done? If Y goes first, can X still be done?
   - When X-then-Y works and Y-then-X does not (Y would block X's path or destination), X is a prerequisite.
     Objects under, behind or inside another object's zone are the usual prerequisites. When paths cross or
     destinations overlap, assume the order matters until you are sure it does not.
   - Write every prerequisite you establish into dependency_analysis as a line
     "ORDER: <X> before <Y> because <reason>", naming objects exactly as you name them in track_object.
     These lines are carried to the next step.

D. Choosing the {n} proposals
   - Propose only actions that pass the order test; with independent subtasks, offer genuinely different options.
   - If a prerequisite is pending (here or in the constraint context), ALL {n} proposals must act on it first;
     vary how (grasp, approach, placement), never which object.

E. Writing each action
   - Say where the task stands in phase (approaching, interacting, transporting or finishing).
   - Objects never move by themselves: name what the hand does ("grasp the cup and lift it", not "the cup rises").
   - Describe motions at the level of reach, grasp, lift, carry, place, push or open; no distances or coordinates.
   - One right hand only; nothing that needs two hands.
   - Do not jump ahead: if the object is far from the hand, the action still covers reaching it.
   - Start with the verb and do not mention a robot, arm or gripper. Commit to one choice: no "/" and no "or".
   - If the goal is already met, every proposal's action is exactly "{FINISH_ACTION}".
   - track_object is the one object that moves in the action; its motion is tracked in the video.

Return phase, dependency_analysis, valid_objects (objects safe to move right now) and proposals: a list of
EXACTLY {n} items, each with action, track_object and reasoning (why it is valid now)."""


def rollout_ranking_prompt(goal: str, candidates: Sequence[tuple[int, str]]) -> str:
    """Ask for a score of every labelled tile of the grid image (one rollout per tile).

    Args:
        goal: the task goal.
        candidates: (grid id, action text) per tile, in grid order.

    Raises:
        ConfigError: empty goal or candidates, repeated or negative ids, empty action texts.
    """
    goal = _need_text("goal", goal)
    if not candidates:
        raise ConfigError("rollout ranking needs at least one candidate, got none")
    ids = [_need_int("candidate id", cid, 0) for cid, _ in candidates]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"candidate ids must be distinct, got {ids}")
    lines = "\n".join(f'ID {cid}: "{_need_text(f"action of ID {cid}", action)}"' for cid, action in candidates)
    k = len(candidates)
    return f"""Score {k} imagined rollouts; each is a short video of a hand performing a candidate action.

GOAL: "{goal}"
IMAGE 1: a grid of {k} tiles. In each tile the upper half is the start frame with the tracked object's motion
drawn over it as coloured tracks (red early, blue late), a cyan line separates it from the lower half, which is
the video's last frame. A yellow "ID: k" label names the tile.
ACTIONS:
{lines}

Apply these checks to every tile in order and stop at the first one that fails:
1. Target: did the object the action names move? Wrong object or nothing moving: score 0.0.
2. Physics: is the motion physically possible? Melting, bending, teleporting, or objects appearing or
   vanishing: score at most 0.1.
3. Motion (upper half): do the tracks go where the action says, the whole way? Wrong direction, drift, stalls
   or a path cut short: score at most {FAILURE_MAX_SCORE}, success false.
4. Result (lower half): does the last frame show the action's intended outcome and progress toward the goal?
   No: score at most {FAILURE_MAX_SCORE}, success false. Yes: a score from {SUCCESS_MIN_SCORE} to 1.0, higher for
   cleaner and more exact results, success true.

Return rankings with one entry per tile: candidate_id (the tile's ID), success, score and a short reason."""


def state_verification_prompt(action: str, goal: str) -> str:
    """Ask whether the executed step reached its intended state (images: start, current, target).

    Raises:
        ConfigError: empty action or goal.
    """
    action, goal = _need_text("action", action), _need_text("goal", goal)
    return f"""Decide whether a manipulation step succeeded.

STEP: {action}
GOAL OF THE TASK: {goal}
IMAGE 1 (START): the scene before the step.
IMAGE 2 (CURRENT): the scene after the robot stopped.
IMAGE 3 (TARGET): the last frame of the video plan for this step, i.e. what success looks like.

1. Work out what the step physically demands (e.g. "insert": inside the cavity and flush; "place on": resting
   stably on the support; "open": the part moved to its open position).
2. Compare IMAGE 1 with IMAGE 2: what changed, and did the intended object move as intended?
3. Check IMAGE 2 alone against the demands from 1.
4. Compare IMAGE 2 with IMAGE 3: is the object's state close enough to the planned result?

Tell apart a step that changed nothing from one that changed the wrong thing or stopped short. Return success and a
reason naming the demand that is or is not met and whether the change 1->2 matches the planned change 1->3."""


def recovery_prompt(goal: str, failed_action: str, image_size: tuple[int, int]) -> str:
    """Ask for a recovery mode and, for a push, one contact point, a finger and video prompt P.

    Image 1 is the current observation (the one the contact star is drawn on), image 2 the target state.

    Raises:
        ConfigError: empty goal or action, or an image size that is not two ints >= 1.
    """
    goal, failed_action = _need_text("goal", goal), _need_text("failed action", failed_action)
    if len(image_size) != 2:
        raise ConfigError(f"image_size must be (width, height), got {image_size!r}")
    w, h = (_need_int("image width", image_size[0], 1), _need_int("image height", image_size[1], 1))
    fingers = "|".join(CONTACT_FINGERS)
    return f"""A manipulation step did not reach its target. Choose how to repair it.

GOAL OF THE TASK: {goal}
FAILED STEP: {failed_action}
IMAGE 1: the scene now ({w} x {h} pixels; x grows to the right from 0, y grows downward from 0).
IMAGE 2: the target state the step should have produced.

TASK 1, mode. Compare IMAGE 1 with IMAGE 2 and set recovery_mode:
- "non_prehensile" when one small push or nudge of a single object would plausibly close the remaining gap;
- "grasp" otherwise (the object must be picked up and placed again).
Fill mode_justification with the visible discrepancy and why the chosen mode fits it (one to three sentences each),
and recovery_action with one short right-hand action that repairs the scene, starting with its verb.

TASK 2, contact (non_prehensile only). Choose one object and one single contact point on it whose push moves the
object toward IMAGE 2; give no alternatives. In annotation: enabled true, object_name, and
contact_point_definition describing the touched surface and where on it, ending with "PIXEL: [x, y]" in IMAGE 1
pixels. edit_spec is marker "solid_red_star", anchor "center_of_star_is_contact_point" and a placement
sentence. A small solid red star will be drawn with its centre on that pixel; annotated_image_png_base64 may be
null.

TASK 3, video prompt P (non_prehensile only). prompt_P has enabled true, a short title and the text of P for a video
model that starts from IMAGE 1 with the star and must end on IMAGE 2. P uses labelled sections covering: one
continuous shot with a fixed camera and no cuts, ending exactly on the goal image; the scene and what must never be
touched; framing and margins; the contact point, tied to the centre of the red star; where the hand may and may not
go; a realistic, stable, unwarped hand; a straight-line approach at the star's height with no arcs; contact that
stays on the star without sliding or a second contact; one push with its direction and the motion it causes; and the
end (stop, pause, retract the way it came, leave; no second push). Use must/only/never, exactly one contact point and
exactly one push, no new objects. The last line of P is "CONTACT FINGER: <{fingers}>".

For grasp mode: annotation enabled false with object_name, contact_point_definition, edit_spec and
annotated_image_png_base64 all null; prompt_P enabled false with title and text null."""


@dataclass(frozen=True)
class PushSpec:
    """What the non-prehensile video prompt P describes (all directions as seen in the image)."""

    object_name: str
    """The pushed object, e.g. "blue block"."""
    contact_location: str
    """Where the star sits, e.g. "the camera-left side face of the blue block, halfway up"."""
    push_direction: str
    """E.g. "from camera-left toward camera-right"."""
    goal_state: str
    """The end state, e.g. "the blue block sits centred on top of the red block"."""
    finger: str = "index"
    """The contact finger, one of ``CONTACT_FINGERS``."""
    still_objects: tuple[str, ...] = ()
    """Objects that must stay untouched."""
    entry_side: str = "right"
    """Image side the hand enters from, one of ``PUSH_ENTRY_SIDES``."""


def _listing(names: Sequence[str]) -> str:
    """Names as prose, "the a, the b and the c" (an article is added where a name has none)."""
    named = [n if n.lower().startswith(("the ", "a ", "an ")) else f"the {n}" for n in names]
    return named[0] if len(named) == 1 else ", ".join(named[:-1]) + " and " + named[-1]


def push_video_prompt(spec: PushSpec) -> str:
    """Prompt P for a first-last-frame video of one push; its last line is ``CONTACT FINGER: <finger>``.

    Raises:
        ConfigError: an unknown finger or entry side, or an empty text field.
    """
    if spec.finger not in CONTACT_FINGERS:
        raise ConfigError(f"finger {spec.finger!r} is not a contact finger; allowed: {list(CONTACT_FINGERS)}")
    if spec.entry_side not in PUSH_ENTRY_SIDES:
        raise ConfigError(f"entry_side {spec.entry_side!r} is not allowed; allowed: {list(PUSH_ENTRY_SIDES)}")
    obj = _need_text("object_name", spec.object_name)
    where = _need_text("contact_location", spec.contact_location)
    direction = _need_text("push_direction", spec.push_direction)
    goal = _need_text("goal_state", spec.goal_state)
    if spec.still_objects:
        still = _listing([_need_text("still object", o) for o in spec.still_objects])
        one = len(spec.still_objects) == 1
        scene = (f"{still[0].upper()}{still[1:]} must stay exactly where {'it is' if one else 'they are'} and "
                 f"{'is' if one else 'are'} never touched.")
    else:
        still, scene = "any other object", "Every other object must stay exactly where it is and is never touched."
    f = spec.finger
    return f"""GLOBAL: The START image is the first frame and the GOAL image is the last frame; the last frame must match the
goal image in camera view and in every object's pose. One continuous shot, fixed camera, no cuts.

SCENE: A tabletop with the {obj}. {scene}

FRAMING: The same view as the START image, with margin around the {obj}; the {obj} and the whole hand stay fully
visible.

CONTACT TARGET: A small solid red star marks {where}. The centre of the star is the only point where the {f}
fingertip touches the {obj}.

SPATIAL LIMITS: The hand only moves in the part of the image between its entry side and the star; it never passes
over {still} and never leaves the frame while it acts.

HAND: One adult right human hand of normal size, not close to the camera, entering from the {spec.entry_side} of the
image. The {f} finger is extended; the fingers keep their shape (no warping) and the pose stays stable.

APPROACH: The {f} fingertip travels along one straight line at the height of the star. It never comes down from
above, never arcs and never rises over the top of the {obj}.

CONTACT RULE: From first touch until the {obj} stops, the fingertip stays on the star and covers it: no sliding, no
rolling over an edge, no second contact point.

ACTION: One smooth push {direction}, so that {goal}. Exactly one push.

END: When the {obj} is in place the finger stops, pauses briefly, pulls straight back the way it came and leaves the
frame. No second push, no other contact. Realistic contact physics. Silent.

CONTACT FINGER: {f}"""
