"""A live 3D view of the robot in Foxglove, over Foxglove's WebSocket protocol.

    from host_sdk.view import LiveView
    with LiveView(port=8765) as view:          # prints nothing; view.url is ws://127.0.0.1:8765
        view.publish_telemetry(robot.telemetry(), commanded={"vx": 0.3, "vy": 0.0,
                                                            "yaw_rate": 0.0})

Open Foxglove (app or https://app.foxglove.dev), "Open connection" -> "Foxglove WebSocket",
``ws://127.0.0.1:8765``; in a 3D panel add a URDF layer with source "Topic" ->
``/robot_description`` (or "Parameter" -> ``/robot_description``). The channels and their
schemas are ``host_sdk.scene``'s (the MCAP log of ``pupper log`` carries the same ones).

The server is the ``foxglove-sdk`` package's (``pip install pupper[view]``), imported only
when a view opens: the SDK's core never imports it. It binds to 127.0.0.1 unless told
otherwise (reach it from another machine through ``ssh -L 8765:localhost:8765``).
Each view has its own foxglove ``Context``, so several views (or a view and a test) can
live in one process. ``publish_telemetry`` publishes at most ``max_rate_hz`` frames a second
(default 50; None: every frame) and says whether it published this one.
"""
import json
import sys
import threading
import time

from host_sdk.errors import PupperError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 50.0
# The URDF goes out again this often on /robot_description (a client that subscribes late
# gets it at the latest then; a subscription to the topic also triggers it at once).
ROBOT_DESCRIPTION_PERIOD_S = 2.0
PARAMETER_NAME = "/robot_description"


class ViewError(PupperError):
    """The live view cannot start (foxglove-sdk missing, address in use, ...)."""


def _import_foxglove():
    try:
        import foxglove
        from foxglove.websocket import Capability, ServerListener
    except ImportError as e:
        raise ViewError("the live view needs the foxglove-sdk package: pip install "
                        "'pupper[view]' (%s)" % e) from e
    return foxglove, Capability, ServerListener


class LiveView:
    """A Foxglove WebSocket server publishing the robot's state (see the module doc).

    ``host``/``port``: where to listen (port 0: any free port; ``port`` and ``url`` then say
    which). ``urdf_xml``: the robot description to publish (default: ``pupper urdf``'s).
    """

    def __init__(self, host=DEFAULT_HOST, port=DEFAULT_PORT, urdf_xml=None,
                 max_rate_hz=DEFAULT_RATE_HZ):
        from host_sdk import scene as scene_mod
        from host_sdk import urdf as urdf_mod

        foxglove, capability, server_listener = _import_foxglove()
        if max_rate_hz is not None and not max_rate_hz > 0:
            raise ViewError("max_rate_hz must be > 0 or None, got %r" % (max_rate_hz,))
        self._scene = scene_mod.RobotScene()
        self._description_topic = scene_mod.ROBOT_DESCRIPTION_TOPIC
        self.urdf_xml = urdf_mod.urdf_xml() if urdf_xml is None else str(urdf_xml)
        self.min_period_s = 0.0 if max_rate_hz is None else 1.0 / float(max_rate_hz)
        self._lock = threading.Lock()
        self._last_publish = -float("inf")
        self._last_description = -float("inf")
        self._description_wanted = threading.Event()
        self.published = 0
        self._closed = False
        self._context = foxglove.Context()
        view = self
        urdf_text = self.urdf_xml

        class Listener(server_listener):
            def on_get_parameters(self, client, param_names, request_id=None):
                if param_names and PARAMETER_NAME not in param_names:
                    return []
                return [foxglove.Parameter(PARAMETER_NAME, value=urdf_text)]

            def on_subscribe(self, client, channel):
                if channel.topic == scene_mod.ROBOT_DESCRIPTION_TOPIC:
                    view._description_wanted.set()

        try:
            self._server = foxglove.start_server(
                name="pupper", host=host, port=int(port), context=self._context,
                capabilities=[capability.Parameters], server_listener=Listener())
        except Exception as e:
            raise ViewError("cannot serve Foxglove on %s:%s: %s" % (host, port, e)) from e
        self.host = host
        self.port = int(self._server.port)
        self.url = "ws://%s:%d" % (host, self.port)
        self._channels = {}
        for topic, schema_name in scene_mod.TOPICS.items():
            sch = foxglove.Schema(name=schema_name, encoding="jsonschema",
                                  data=json.dumps(scene_mod.SCHEMAS[schema_name]).encode())
            self._channels[topic] = foxglove.Channel(topic, schema=sch, message_encoding="json",
                                                     context=self._context)
        self._publish_description(time.monotonic())

    def _publish_description(self, now):
        self._description_wanted.clear()
        self._last_description = now
        self._channels[self._description_topic].log(
            self._scene.robot_description_message(self.urdf_xml), log_time=time.time_ns())

    def publish_telemetry(self, telemetry, commanded=None, ground_truth=None):
        """Publish one frame's messages (``host_sdk.scene.RobotScene.messages``); False when
        skipped by the rate limit or after ``close()``.

        ``telemetry``: a ``host_sdk.Telemetry`` (or an object with its field names);
        ``commanded``: None or {vx, vy, yaw_rate, foot_targets (12 floats, body frame)};
        ``ground_truth``: None or {base_pos (3), base_quat (w, x, y, z)[, base_lin_vel]}."""
        now = time.monotonic()
        with self._lock:
            if self._closed or now - self._last_publish < self.min_period_s:
                return False
            self._last_publish = now
            if (self._description_wanted.is_set()
                    or now - self._last_description >= ROBOT_DESCRIPTION_PERIOD_S):
                self._publish_description(now)
            log_time = time.time_ns()
            for topic, msg in self._scene.messages(telemetry, log_time, commanded, ground_truth):
                self._channels[topic].log(msg, log_time=log_time)
            self.published += 1
            return True

    def close(self):
        """Stop the server (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for ch in self._channels.values():
                ch.close()
            self._server.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return "<LiveView %s%s>" % (self.url, " closed" if self._closed else "")


def foxglove_layout_json():
    """A Foxglove layout (JSON, foxglove-sdk's layout format) for these channels: a 3D panel
    with the URDF layer on ``/robot_description`` following ``base`` in ``world``, plots of
    commanded, measured and true body velocity and of roll and pitch, and the status.
    Import it in Foxglove (Layouts -> Import from file)."""
    try:
        import foxglove.layouts as fl
    except ImportError as e:
        raise ViewError("the layout needs the foxglove-sdk package: pip install "
                        "'pupper[view]' (%s)" % e) from e
    from host_sdk import scene as sc

    def plot(title, series):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=value, label=label) for value, label in series]))

    vel = sc.BODY_VELOCITY_TOPIC
    three_d = fl.ThreeDeePanel(title="Pupper", config=fl.ThreeDeeConfig(
        follow_tf=sc.BASE_FRAME, fixed_frame=sc.WORLD_FRAME,
        layers={"pupper-urdf": fl.BaseRendererUrdfLayerSettings(
            instance_id="pupper-urdf", layer_id="foxglove.Urdf", label="Pupper", visible=True,
            source_type="topic", topic=sc.ROBOT_DESCRIPTION_TOPIC, display_mode="visual")}))
    side = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=plot("forward speed (m/s)", [
            (vel + ".commanded.vx", "commanded"), (vel + ".measured.vx", "measured (legs)"),
            (vel + ".ground_truth.vx", "ground truth")])),
        fl.SplitItem(proportion=1, content=plot("yaw rate (rad/s)", [
            (vel + ".commanded.yaw_rate", "commanded"), (vel + ".measured.yaw_rate", "gyro"),
            (vel + ".ground_truth.yaw_rate", "ground truth")])),
        fl.SplitItem(proportion=1, content=plot("attitude (rad)", [
            (sc.IMU_TOPIC + ".roll_rad", "roll"), (sc.IMU_TOPIC + ".pitch_rad", "pitch")])),
        fl.SplitItem(proportion=1, content=fl.RawMessagesPanel(
            title="mode and faults", config=fl.RawMessagesConfig(topic_path=sc.STATUS_TOPIC))),
    ])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(proportion=1, content=side)]))
    return layout.to_json()


def add_view_arguments(parser):
    """``--view`` (serve a live view to Foxglove) and ``--view-port`` (default 8765)."""
    parser.add_argument("--view", action="store_true",
                        help="serve a live 3D view to Foxglove on 127.0.0.1 (needs "
                             "pupper[view]; the URL is printed on stderr)")
    parser.add_argument("--view-port", type=int, default=DEFAULT_PORT, metavar="PORT",
                        help="WebSocket port of --view (default: %(default)s; 0: any free)")


def open_view_from_args(args, stream=None):
    """A ``LiveView`` if ``args.view`` (printing ``foxglove: URL`` on ``stream``, default
    stderr), else None. Raises ``ViewError`` when it cannot start."""
    if not getattr(args, "view", False):
        return None
    view = LiveView(port=getattr(args, "view_port", DEFAULT_PORT))
    out = sys.stderr if stream is None else stream
    out.write("foxglove: %s\n" % view.url)
    out.flush()
    return view


class EmulatorTelemetry:
    """The emulator's own state in the shape of a ``host_sdk.Telemetry``, for a view of an
    emulator whose telemetry goes to another program (``pupper sim serve --view``): the
    plant's joint angles, velocities, joint-side currents and joint torques, the true body
    attitude and rates, the firmware's mode and status word; ``ground_truth`` is the
    body pose and velocity of the same snapshot (``emulator_ground_truth``'s dict; None on
    the dyno scene, which has no body)."""

    __slots__ = ("q", "dq", "current", "tau", "quat", "gyro", "accel", "mode", "status",
                 "tick", "seq", "ground_truth")

    def __init__(self, emulator):
        from host_sdk.scene import ground_truth_of

        with emulator.lock:
            st = emulator.plant.state()
            imu = emulator.plant.imu.sample
            self.mode = int(emulator.mode or 0)
            self.status = emulator.status
            self.tick = emulator.ticks
        self.seq = 0
        self.q = st.q
        self.dq = st.dq
        self.current = st.joint_current_a
        self.tau = st.joint_torque_nm
        robot = st.base_pos is not None        # False on the dyno scene: no body
        self.quat = st.base_quat if robot else (1.0, 0.0, 0.0, 0.0)
        self.gyro = st.base_ang_vel if robot else (0.0, 0.0, 0.0)
        self.accel = imu[3:6]
        self.ground_truth = ground_truth_of(st) if robot else None
