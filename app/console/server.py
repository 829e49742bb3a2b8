"""The operator console: one viser server over one simulated episode.

``ConsoleApp`` wires the core's objects together and stays thin: the episode
runs in ``EpisodeRunner`` on a daemon thread, every decision point goes through
the shared ``OperatorSession``, and the panels only display events and turn
clicks into ``Decision``s. Episode listeners run on the robot's thread, so they
just record the status and hand the drawing to the console's UI thread.

Example:
    app = ConsoleApp(port=8080)
    app.start()        # open http://127.0.0.1:8080
    ...
    app.stop()
"""

from __future__ import annotations

import logging
import secrets
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from app.console.control import ControlGate, answer_gate
from app.console.decision_panel import DecisionPanel, MotionPanel, RolloutChoicePanel
from app.console.flow_panel import FlowPanel
from app.console.goal_box import GoalBox
from app.console.grasp_panel import GraspPanel
from app.console.grasp_view import GraspView, key_configurations
from app.console.hand_view import HandView
from app.console.observed_arm import MirroredWorld, ObservedArm
from app.console.panel_base import KindPanel
from app.console.proposal_panel import ProposalPanel
from app.console.pump import UiPump
from app.console.recovery_panel import RecoveryPanel
from app.console.replay import ReplayPanel
from app.console.rollout_panel import RolloutPanel, top_rollout_id
from app.console.rollout_viewer import RecordingImaginer, RolloutViewer
from app.console.scene_view import SceneView, add_layer_controls
from app.console.shortcuts import Shortcuts
from app.console.status import ConsoleStatus, RolloutProgressView
from app.console.verification_panel import VerificationPanel
from app.console.ws_guard import ClientCounter, guarded_viser_server
from app.guard import MAX_WS_CLIENTS, RequestGuard
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, GoalError
from novaplan_core.supervisor import Decision, DecisionRequest, OperatorSession

if TYPE_CHECKING:
    from app.services_console import ServicesEpisode
    from novaplan_core.planning.loop import EpisodeEvent, EpisodeResult, EpisodeRunner
    from novaplan_core.sim.injection import Injection
    from novaplan_core.sim.world import SimWorld

log = logging.getLogger(__name__)

EPISODE_JOIN_TIMEOUT_S = 10.0
"""How long ``stop`` waits for the episode thread to wind down after aborting it, seconds."""


class ConsoleApp:
    """The viser operator console for one episode of a task.

    Args:
        host: Interface the viser server binds to.
        port: Port of the viser server (viser takes the next free one if it is busy;
            see ``port`` after ``start``).
        task_name: Task for ``novaplan_core.sim.tasks.make_task``.
        seed: Seed of the world layout, the task and the episode.
        cfg: Pipeline configuration; the paper's defaults when None.
        runs_root: Directory the episode's run directory is created in.
        autostart: Start the episode as soon as the console is up; otherwise the
            operator presses "Start episode" (or call ``start_episode``).
        realtime_factor: 1 paces robot motion to wall-clock time so the operator can
            watch it and E-STOP it; 0 runs the physics as fast as it goes.
        grasp_proposer: grasp backend for the episode (None: the built-in sampler).
        segmenter: masks of the tracked object in rollouts (``--segmenter sam3``; None: the palette).
        api_port: Port of the HTTP API (``app.api``) served beside the console on ``host``
            (0: any free port; None: no API).
        api_token: The control token: controlling API requests carry it as a bearer token, and a
            browser that enters it becomes the console's one controlling client (the others only
            watch). None: a fresh ``secrets.token_urlsafe`` one; see ``api_token``.
        injections: failures to inject into the simulated world (``novaplan_core.sim.injection``),
            for recovery demos.
        allowed_origins: Origins besides the console's own whose pages may use its WebSockets and API
            (``scheme://host[:port]``; ``app.guard``).
        allowed_hosts: Host names besides ``host`` and the loopback names the servers answer to.
        max_clients: Most concurrent WebSocket clients, per server (viser's and the API's event stream).
        goal: The goal in the operator's words on the task's scene (None: the task's own goal); the
            "Goal" box starts with it and stays editable while no episode runs.
        services: run the episode on this handoff cell with every role through its adapter
            (``app.services_console``, ``--backends services``) instead of the simulated world: the 3D
            view draws the robot from the cell's observed joints and the objects only as the camera's
            cloud; ``task_name`` and ``grasp_proposer`` are the services'; injections are refused and
            the goal goes to the planner unchecked (no simulated scene to check it on).
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        task_name: str = "block_stacking",
        seed: int = 0,
        cfg: NovaPlanConfig | None = None,
        runs_root: Path = Path("runs"),
        autostart: bool = True,
        realtime_factor: float = 1.0,
        grasp_proposer: object = None,
        segmenter: object = None,
        api_port: int | None = None,
        api_token: str | None = None,
        injections: tuple[Injection, ...] = (),
        allowed_origins: tuple[str, ...] = (),
        allowed_hosts: tuple[str, ...] = (),
        max_clients: int = MAX_WS_CLIENTS,
        goal: str | None = None,
        services: ServicesEpisode | None = None,
    ):
        if services is not None and injections:
            raise ConfigError(f"injections {[str(i) for i in injections]}: failures are injected into the simulated "
                              "world, which a services console does not have (give them to the controller's side)")
        self._services = services
        self._injections = tuple(injections)
        self._guard = RequestGuard(host, allowed_origins=allowed_origins, allowed_hosts=allowed_hosts)
        """Host/Origin policy of both servers; their ports are added once bound."""
        self._max_clients = max_clients
        self._viser_clients: ClientCounter | None = None
        self._realtime_factor = realtime_factor
        self._grasp_proposer = grasp_proposer
        self._segmenter = segmenter
        self._host = host
        self._port = port
        self._task_name = task_name
        self._seed = seed
        self._cfg = cfg or NovaPlanConfig()
        self._runs_root = Path(runs_root)
        self._autostart = autostart
        self._world: SimWorld | None = None
        self._mirror: MirroredWorld
        if services is not None:
            self._task_goal = services.goal
            self._mirror = ObservedArm(services.cell.model)  # the robot as the handoff reports it
        else:
            from novaplan_core.sim.tasks import make_task, make_world  # the simulated world's path only

            base_task = make_task(task_name, seed)
            self._task_goal = base_task.goal
            self._world = self._mirror = make_world(base_task, seed)  # the task's scene, props included
        self._goal = goal.strip() if goal and goal.strip() else self._task_goal
        self._goal_box: GoalBox | None = None
        self._session = OperatorSession()
        self._session.listeners.append(self._on_request)
        self._progress_view: RolloutProgressView | None = None
        self._status = ConsoleStatus()
        self._pump = UiPump(self._handle, self._redraw)
        self._server: viser.ViserServer | None = None
        self._scene: SceneView | None = None
        self._decisions: DecisionPanel | None = None
        self._rollouts: RolloutPanel | None = None
        self._control: ControlGate | None = None
        self._panels: dict[str, KindPanel] = {}
        self._grasp_view: GraspView | None = None
        self._viewer: RolloutViewer | None = None
        self._hand_view: HandView | None = None
        self._recorder: RecordingImaginer | None = None
        self._runner: EpisodeRunner | None = None
        self._thread: threading.Thread | None = None
        self._result: EpisodeResult | None = None
        self._top_rollout: int | None = None
        self._episode_lock = threading.Lock()
        self._stopped = False
        self._paused = False
        self._replay: ReplayPanel | None = None
        self._api_port = api_port
        self._api_token = api_token if api_token is not None else secrets.token_urlsafe(24)
        self._api: Any = None
        self.event_listeners: list[Callable[[EpisodeEvent], None]] = []
        """Also called with every episode event, on the episode thread (the HTTP API streams them)."""

    # -- public API ------------------------------------------------------------

    @property
    def world(self) -> SimWorld:
        """The live simulated world (take ``world.lock`` to read ``world.data``).

        Raises:
            ConfigError: a services console has no simulated world (see ``mirror``).
        """
        if self._world is None:
            raise ConfigError("this console runs through the services (--backends services): it has no simulated "
                              "world; its 3D view mirrors the robot's observed joints (ConsoleApp.mirror)")
        return self._world

    @property
    def mirror(self) -> MirroredWorld:
        """What the 3D view draws: the simulated world, or the robot posed from the cell's observations."""
        return self._mirror

    @property
    def services(self) -> ServicesEpisode | None:
        """The handoff cell and roles of a services console (None on the simulated world)."""
        return self._services

    @property
    def session(self) -> OperatorSession:
        """The operator session the episode's decisions go through (shareable with the HTTP API)."""
        return self._session

    @property
    def runner(self) -> EpisodeRunner | None:
        """The episode runner, once the episode has been started."""
        return self._runner

    @property
    def server(self) -> viser.ViserServer | None:
        """The viser server, once ``start`` has been called."""
        return self._server

    @property
    def result(self) -> EpisodeResult | None:
        """What ``EpisodeRunner.run`` returned, once the episode thread has finished."""
        return self._result

    @property
    def status_text(self) -> str:
        """The status line (markdown): step, activity and what the system waits for."""
        return self._status.text

    @property
    def port(self) -> int:
        """The port actually bound (after ``start``), else the one requested."""
        return self._server.get_port() if self._server is not None else self._port

    @property
    def url(self) -> str:
        """Address to open in a browser."""
        return f"http://{self._host}:{self.port}"

    @property
    def api_token(self) -> str:
        """The token that controlling HTTP API requests must carry."""
        return self._api_token

    @property
    def api_url(self) -> str | None:
        """Address of the HTTP API and episode browser (after ``start``), None without one."""
        return self._api.url if self._api is not None else None

    @property
    def control(self) -> ControlGate | None:
        """Who controls the console's decisions (after ``start``)."""
        return self._control

    @property
    def panels(self) -> dict[str, KindPanel]:
        """The decision panels by request kind (after ``start``)."""
        return dict(self._panels)

    @property
    def episode_running(self) -> bool:
        """True while the episode thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Bind the viser server, build the UI and (if ``autostart``) start the episode."""
        if self._server is not None:
            raise RuntimeError("ConsoleApp.start() was already called")
        # viser's WebSocket and pages pass the same Host/Origin checks as the API (app/console/ws_guard.py).
        server, self._viser_clients = guarded_viser_server(self._guard, max_clients=self._max_clients,
                                                           host=self._host, port=self._port,
                                                           label="NovaPlan console", verbose=False)
        self._server = server
        server.gui.configure_theme(control_width="large", show_share_button=False)
        gate = self._may_decide
        self._decisions = DecisionPanel(
            server,
            on_decision=self._submit,
            on_estop=self.estop,
            on_auto_approve=self._session.set_auto_approve,
            on_start=self._start_clicked,
            gate=gate,
            on_pause=self.pause,
        )
        self._progress_view = RolloutProgressView(server.gui, self._status,
                                                  order=self._decisions.status.order + 0.5)
        self._control = control = ControlGate(server, self._api_token, order=self._decisions.control_order)
        self._goal_box = GoalBox(server, self._goal, self._task_goal, control=control,
                                 order=self._decisions.control_order + 0.1)
        self._scene = SceneView(server, self._mirror)
        self._grasp_view = GraspView(server, self._mirror)
        if self._services is not None:
            self._add_services_note(server)
        submit = self._submit
        # Panels in the loop's order within a step; the rollout images sit under the rollout choice.
        panels: list[KindPanel] = [ProposalPanel(server, submit=submit, gate=gate, control=control)]
        panels.append(RolloutChoicePanel(server, submit=submit, gate=gate, control=control,
                                         on_candidate=lambda rid: self._pump.post(("candidate", rid))))
        self._rollouts = RolloutPanel(server)
        panels[-1].follow(self._rollouts.folder)  # the grid moves up with the rollout choice
        self._viewer = self._rollout_viewer(server, panels[-1], control)
        self._hand_view = HandView(server)
        panels += [
            FlowPanel(server, submit=submit, gate=gate),
            GraspPanel(server, self._grasp_view, submit=submit, gate=gate, control=control),
            MotionPanel(server, submit=submit, gate=gate),
            VerificationPanel(server, submit=submit, gate=gate),
            RecoveryPanel(server, submit=submit, gate=gate, control=control),
        ]
        self._panels = {p.kind: p for p in panels}
        grasps = self._grasp_view
        self._shortcuts = Shortcuts(server, lambda: self._panels, control, self.estop, grasps.next_kept,
                                    order=self._decisions.control_order + 0.05)
        decisions = self._decisions
        control.set_lockable(lambda: [h for p in self._panels.values() for h in p.controls]
                             + [decisions.abort, decisions.pause, decisions.auto_approve, decisions.start])
        for panel in panels:  # the pending decision's folder moves up under the status line
            panel.pending_order = self._decisions.pending_order
        self._replay = ReplayPanel(server, self._runs_root, self._mirror.model)
        add_layer_controls(server, self._scene)
        self._pump.start()
        if self._api_port is not None:
            from app.api import ApiServer, create_api  # deferred: FastAPI only when the API is wanted

            api = create_api(self, self._api_token, self._runs_root, guard=self._guard,
                             max_ws_clients=self._max_clients)
            self._api = ApiServer(api, host=self._host, port=self._api_port)
            self._api.start()
            self._guard.add_port(self._api.port)
        if self._autostart:
            try:
                self.start_episode()
            except GoalError:  # shown in the goal box; the operator edits it and presses Start
                self._decisions.set_start_available(True)
        else:
            self._decisions.set_start_available(True)
        self._pump.post(("refresh", None))

    def start_episode(self) -> None:
        """Build the task and the runner and run the episode on a daemon thread.

        Raises:
            RuntimeError: If an episode was already started (one per console).
        """
        with self._episode_lock:
            if self._runner is not None:
                raise RuntimeError("this console already ran its episode; start a new console for another")
            # Deferred: the loop pulls in the whole pipeline, which the UI modules do not need.
            from novaplan_core.planning.loop import EpisodeRunner

            if self._services is not None:
                self._runner = self._services_runner(EpisodeRunner)
            else:
                from novaplan_core.sim.tasks import make_task

                world = self.world
                task = self._task_with_goal(make_task(self._task_name, self._seed))
                self._recorder = RecordingImaginer(world.default_imaginer())  # the viewer's videos
                self._runner = EpisodeRunner(
                    world,
                    task,
                    self._session,
                    self._cfg,
                    runs_root=self._runs_root,
                    seed=self._seed,
                    listeners=[self._on_event],
                    realtime_factor=self._realtime_factor,
                    grasp_proposer=self._grasp_proposer,
                    imaginer=self._recorder,
                    segmenter=self._segmenter,
                    injections=self._injections,
                )
            if self._paused:
                self._runner.paused.set()
            self._thread = threading.Thread(target=self._run_episode, name="episode", daemon=True)
            self._thread.start()
        if self._decisions is not None:
            self._decisions.set_start_available(False)

    def _services_runner(self, runner_cls: type[EpisodeRunner]) -> EpisodeRunner:
        """The episode on the handoff cell, every role through its adapter (the goal box's text to the planner)."""
        services = self._services
        if services is None:
            raise ConfigError("not a services console: its episode runs on the simulated world")
        goal = (self._goal_box.value if self._goal_box is not None else self._goal) or self._task_goal
        self._goal = goal
        task = services.task(self._seed, goal=goal)
        roles = services.runner_roles(task, self._cfg)
        self._recorder = RecordingImaginer(roles.pop("imaginer"))  # the viewer's videos
        if self._goal_box is not None:
            if goal != self._task_goal:
                self._goal_box.show("Sent to the planner as written: a services console has no simulated scene "
                                    "to check a goal on.")
            self._goal_box.set_editable(False)
        return runner_cls(services.cell, task, self._session, self._cfg, runs_root=self._runs_root, seed=self._seed,
                          listeners=[self._on_event], imaginer=self._recorder, segmenter=self._segmenter, **roles)

    def _add_services_note(self, server: viser.ViserServer) -> None:
        """Say in the panel and in the 3D view what a services console shows, and what it cannot."""
        services = self._services
        if services is None:
            return
        server.gui.add_markdown(
            f"**Services:** {services.describe()}. The robot is drawn from the controller's observed joints and "
            "the objects only as the camera's point cloud: no simulated twin, so no object meshes, no failure "
            "injection and no goal check on a simulated scene.")
        server.scene.add_label("/services/note", "robot: observed joints (file handoff); objects: camera cloud only "
                               "(no simulated twin)", position=(0.0, 0.0, 1.15))

    def _task_with_goal(self, task: Any) -> Any:
        """``task``, or its scene with the goal box's text when that differs from the task's goal.

        Raises:
            GoalError: the offline planner cannot use the text or the camera does not see an object
                it names (the goal box shows why).
        """
        goal = self._goal_box.value if self._goal_box is not None else self._goal
        self._goal = goal or task.goal
        if self._goal == task.goal:
            return task
        from novaplan_core.sim.tasks.goal_task import GoalTask, check_goal_in_scene

        free = GoalTask(task, self._goal)
        try:
            plan = check_goal_in_scene(free, self.world, self._seed)
        except GoalError as exc:
            if self._goal_box is not None:
                self._goal_box.show(f"**Goal refused:** {exc}")
            self._status.set_note("Goal refused: see the Goal box; edit it and press Start episode.")
            self._pump.post(("refresh", None))
            raise
        if self._goal_box is not None:
            self._goal_box.show("Understood: " + "; ".join(s.description for s in plan.steps))
            self._goal_box.set_editable(False)
        return free

    def pause(self, paused: bool = True) -> None:
        """Hold the executing motion at its next tick (``paused``) or let it go on; a no-op between motions."""
        self._paused = bool(paused)
        if self._runner is not None:
            (self._runner.paused.set if paused else self._runner.paused.clear)()
        self._status.set_note("Motion paused: the arm holds its pose." if paused else "Motion resumed.")
        self._pump.post(("refresh", None))

    @property
    def replay(self) -> ReplayPanel | None:
        """The replay folder (after ``start``)."""
        return self._replay

    def estop(self) -> None:
        """E-STOP: halt the arm, abort the episode and lock the decision buttons."""
        if self._runner is not None:
            self._runner.stop_event.set()
        self._session.abort()
        self._status.on_stop("Arm halted, episode aborted by the operator.")
        if self._decisions is not None:
            self._decisions.disable_all()
            self._decisions.set_start_available(False)
        for panel in self._panels.values():
            panel.show_request(None)
        self._pump.post(("refresh", None))

    def stop(self) -> None:
        """Abort any running episode, then shut the UI thread and the viser server down (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        if self._runner is not None:
            self._runner.stop_event.set()
        self._session.abort()
        if self._thread is not None:
            self._thread.join(timeout=EPISODE_JOIN_TIMEOUT_S)
            if self._thread.is_alive():
                log.warning("episode thread still running %.0f s after abort", EPISODE_JOIN_TIMEOUT_S)
        from novaplan_core.planning.rollout_pool import join_rollout_workers

        join_rollout_workers()  # rollouts a stopped batch left running: joined, not abandoned
        self._pump.stop()
        if self._viewer is not None:
            self._viewer.close()
        if self._api is not None:
            self._api.stop()
        if self._server is not None:
            self._server.stop()

    # -- episode thread ----------------------------------------------------------

    def _run_episode(self) -> None:
        runner = self._runner
        if runner is None:
            return
        try:
            self._result = runner.run()
            self._status.on_episode_end("Episode finished.")
        except Exception as exc:  # the console stays up to show what went wrong
            log.exception("episode failed")
            self._status.on_episode_end(f"Episode failed: {type(exc).__name__}: {exc}")
        finally:
            if self._goal_box is not None:
                self._goal_box.set_editable(True)
            self._pump.post(("episode_end", None))

    def _on_event(self, event: EpisodeEvent) -> None:
        """Episode listener: record the status now, draw later on the UI thread."""
        self._status.on_event(event)
        for cb in list(self.event_listeners):
            try:
                cb(event)
            except Exception:  # a broken viewer must not stall the robot loop
                log.exception("episode event listener failed")
        if event.kind == "tick":
            self._pump.mark_dirty()
        else:
            self._pump.post(("event", event))

    def _on_request(self, request: DecisionRequest | None) -> None:
        """Operator-session listener: a decision became pending (or was resolved)."""
        self._status.on_request(request)
        self._pump.post(("request", request))

    # -- UI thread ---------------------------------------------------------------

    def _handle(self, item: tuple[str, Any]) -> None:
        kind, value = item
        if self._decisions is None or self._rollouts is None or self._scene is None:
            return
        if kind == "event":
            self._show_event(value, self._scene, self._rollouts, self._decisions)
        elif kind == "request":
            request = value if not self._status.finished else None
            self._decisions.show_request(request)
            for panel in self._panels.values():
                panel.show_request(request)
            if self._control is not None:
                self._control.sync_viewers()  # viewers see the newly enabled controls greyed out
            if self._viewer is not None and request is not None and request.kind != "choose_rollout":
                self._viewer.close_all()  # the rollout is chosen: give the 3D view back
        elif kind == "candidate":
            self._rollouts.show_candidate_flow(int(value))
        elif kind == "episode_end":
            self._disable_decisions()
            self._scene.sync_robot()
        self._decisions.set_status(self._status.text)
        if self._progress_view is not None:
            self._progress_view.refresh()

    def _show_event(
        self, event: EpisodeEvent, scene: SceneView, rollouts: RolloutPanel, decisions: DecisionPanel
    ) -> None:
        data = event.data
        for panel in self._panels.values():
            panel.show_event(event)
        if event.kind == "observation":
            rollouts.new_step(event.step)
            if self._viewer is not None:
                self._viewer.new_step(event.step)
            if self._hand_view is not None:
                self._hand_view.clear()
            scene.clear_path()  # the last step's planned path is not this step's
            scene.show_observation(data["obs"])
            if isinstance(self._mirror, ObservedArm):  # the cell's joints: what the controller reports
                self._mirror.update(data["obs"].q, data["obs"].gripper)
            scene.sync_robot()
            if self._grasp_view is not None:
                self._grasp_view.clear_ghost()
        elif event.kind == "rollouts_scored":
            scores = list(data.get("scores", []))
            self._top_rollout = top_rollout_id(scores)
            choice = self._panels.get("choose_rollout")
            if isinstance(choice, RolloutChoicePanel):
                choice.set_top(self._top_rollout)
            rollouts.show_scored(
                data["grid_image"],
                list(data.get("flow_images", [])),
                scores,
                data.get("proposal"),
            )
            if self._viewer is not None:
                ids = [int(getattr(s, "rollout_id", i)) for i, s in enumerate(scores)]
                frames = self._recorder.take_batch(ids) if self._recorder is not None else {}
                self._viewer.show_scored(event.step, data["grid_image"], list(data.get("flow_images", [])),
                                         scores, frames)
            scene.clear_path()
        elif event.kind == "grounded":
            if data.get("flow_image") is not None:
                rollouts.show_grounded_flow(data["flow_image"])
            scene.show_path(data.get("Ts_world_tcp"))
            scene.show_grounded_cloud(data.get("points_world"), data.get("colors"))
            if self._hand_view is not None and data.get("hand_flow") is not None:
                self._hand_view.show(data["hand_flow"], data.get("hand_track"), scene.T_world_cam, step=event.step)
        elif event.kind == "trajectory_planned":
            self._show_motion(data)
        elif event.kind == "executed":
            if self._grasp_view is not None:
                self._grasp_view.clear_ghost()
            scene.mark_cloud_stale(event.step)  # the arm moved: the cloud is from before
            self._pose_from_handoff(event.step)
            scene.sync_robot()
        elif event.kind == "verification" and data.get("after") is not None:
            scene.show_observation(data["after"])  # a loop that publishes the post-motion observation
            if isinstance(self._mirror, ObservedArm):
                self._mirror.update(data["after"].q, data["after"].gripper)
            scene.sync_robot()
        elif event.kind in ("episode_done", "error", "aborted"):
            self._disable_decisions()
            scene.sync_robot()
        else:
            scene.sync_robot()

    def _rollout_viewer(self, server: viser.ViserServer, choice: KindPanel, control: ControlGate) -> RolloutViewer:
        """The rollout viewer window, its button in the Rollouts folder, and the rescore acknowledgements."""
        rollouts = self._rollouts

        def answer(event: Any, decision: Decision) -> bool:
            if choice.request is None or not answer_gate(control, event):
                return False
            if isinstance(choice, RolloutChoicePanel) and decision.rollout_id is not None:
                choice.rollout.value = str(decision.rollout_id)  # type: ignore[misc]  # the panel shows it too
            choice.answer(event, lambda: decision)
            return True

        viewer = RolloutViewer(server, answer, on_ack=rollouts.show_ack if rollouts is not None else None,
                               may_decide=control.allows)
        if rollouts is not None:
            rollouts.open_viewer.on_click(lambda event: viewer.open(event.client) if event.client else None)
        if isinstance(choice, RolloutChoicePanel):
            def rescored_in_panel(event: Any) -> None:
                if control.allows(getattr(event, "client_id", None)) and str(choice.rollout.value).isdigit():
                    viewer.request_rescore_ack(int(choice.rollout.value))

            choice.rescore.on_click(rescored_in_panel)
        return viewer

    def _pose_from_handoff(self, step: int) -> None:
        """After a handed-over motion, pose the observed arm at the joints the controller reported.

        The loop logs them as the step's executed joints (``executed.npz``, the handoff's observed
        ``q``) before it announces the motion done; the simulated world moves its own arm instead.
        """
        if not isinstance(self._mirror, ObservedArm) or self._runner is None:
            return
        from novaplan_core.atomic import TornArtifact, load_npz

        try:
            q_log = np.asarray(load_npz(self._runner.log.step_dir(step) / "executed.npz")["q"])
        except (OSError, KeyError, ValueError, TornArtifact):  # the next observation poses it all the same
            log.warning("step %d: no executed joints to pose the observed arm", step)
            return
        if q_log.ndim == 2 and q_log.shape[0] > 0:
            self._mirror.update(q_log[-1])

    def _show_motion(self, data: dict) -> None:
        motion = self._panels.get("approve_motion")
        if not isinstance(motion, MotionPanel):
            return
        motion.show_safety(data.get("safety"))
        traj = data.get("traj")
        if self._grasp_view is None or traj is None or not motion.ghost.value:
            return
        q = np.asarray(getattr(traj, "q", np.zeros((0, 7))))
        gripper = np.asarray(getattr(traj, "gripper", np.zeros(0)))
        self._grasp_view.show_ghosts(key_configurations(q, gripper))

    def _disable_decisions(self) -> None:
        if self._decisions is not None:
            self._decisions.disable_all()
        for panel in self._panels.values():
            panel.show_request(None)

    def _redraw(self) -> None:
        if self._scene is not None:
            self._scene.sync_robot()
        if self._decisions is not None:
            self._decisions.set_status(self._status.text)
            if self._progress_view is not None:
                self._progress_view.refresh()

    # -- viser callbacks -----------------------------------------------------------

    def _may_decide(self, event: Any) -> bool:
        """True if the GUI event comes from the controlling browser (viewers' clicks are ignored)."""
        if self._control is None:
            return False
        return answer_gate(self._control, event)

    def _submit(self, decision: Decision) -> None:
        try:
            self._session.submit(decision)
        except ConfigError as exc:
            self._status.set_note(f"Not accepted: {exc}")
            self._pump.post(("request", self._session.pending))
            return
        self._status.set_note(
            f"Sent: {decision.action}" + (f" {decision.rollout_id}" if decision.rollout_id is not None else "")
        )
        self._pump.post(("refresh", None))

    def _start_clicked(self) -> None:
        try:
            self.start_episode()
        except Exception as exc:  # shown to the operator instead of dying in a viser worker
            log.exception("could not start the episode")
            self._status.set_note(f"Could not start: {exc}")
            self._pump.post(("refresh", None))
