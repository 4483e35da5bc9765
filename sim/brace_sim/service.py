"""The simulator's Zenoh node: publishes sensors, LiDAR, truth and status; takes joint commands,
pushes, resets and stop requests. The physics is in core.Simulator; this file is transport and timing.

Lockstep: for each control tick k the node publishes truth(k) and sensors(k), waits for the joint
command stamped k, then advances the physics by one control tick. Sensors are re-sent while waiting
(a subscriber may still be joining) and a service silent for `lockstep_timeout_s` ends the run with an
error naming it. Real time: ticks are paced by the wall clock, the newest valid command is used, and
a command older than `realtime_command_deadline_s` gives damping only and counts as a deadline miss.
"""

import logging
import os
import queue
import threading
import time

import numpy as np
import zenoh

from brace_sim.config import SimConfig
from brace_sim.core import InvalidCommand, MotorCommand, Simulator
from brace_sim.keys import Keys
from brace_sim.proto import brace_pb2 as pb

log = logging.getLogger("brace.sim")

# Attachment of the watchdog's session-local wake-up sample on the joint-command key.
WAKE = b"brace-sim-wake"


class RunEnded(Exception):
    def __init__(self, state: int, error: str = ""):
        super().__init__(error)
        self.state = state
        self.error = error


def percentile_stats(samples_s: list[float], out: "pb.LatencyStats") -> None:
    out.samples = len(samples_s)
    if samples_s:
        a = np.asarray(samples_s) * 1e6
        out.p50_us, out.p99_us, out.max_us = (float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max()))


class SimNode:
    def __init__(self, session: zenoh.Session, keys: Keys, cfg: SimConfig):
        self.session, self.keys, self.cfg = session, keys, cfg
        self.sim = Simulator(cfg)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.push_inbox: queue.SimpleQueue = queue.SimpleQueue()
        block = zenoh.CongestionControl.BLOCK
        self.pub_sensors = session.declare_publisher(keys.sim_sensors, congestion_control=block, express=True)
        self.pub_truth = session.declare_publisher(keys.sim_truth, congestion_control=block, express=True)
        self.pub_lidar = session.declare_publisher(keys.sim_lidar, congestion_control=block, express=True)
        self.pub_status = session.declare_publisher(keys.sim_status, congestion_control=block)
        # Each reset's scenario also goes out as a put on sim/scene before its first tick, so the
        # stepping service takes the new command schedule (sim/scene is a queryable as well).
        self.pub_scene = session.declare_publisher(keys.sim_scene, congestion_control=block)
        # Joint commands arrive in a zenoh FIFO. Measured here (Python <-> Rust round trip, p50/p99):
        # polling try_recv 57/188 us, blocking recv() 208/426 us, a Python callback into a queue
        # 217/597 us. So lockstep polls (yielding the core) for up to lockstep_spin_us, then blocks.
        # recv() has no timeout: a watchdog thread wakes the wait with a session-local sample tagged
        # WAKE (never seen outside this process).
        self.sub_cmd = session.declare_subscriber(keys.joint_cmd, zenoh.handlers.FifoChannel(4096))
        self._waiting_since: float | None = None
        self._closed = threading.Event()
        self._watchdog = threading.Thread(target=self._wake_lockstep_wait, name="lockstep-watchdog", daemon=True)
        self._watchdog.start()
        self.sub_push = session.declare_subscriber(
            keys.cmd_push, lambda s: self.push_inbox.put((s.payload.to_bytes(), None))
        )
        self.q_push = session.declare_queryable(keys.sim_push, self._on_push)
        self.q_scene = session.declare_queryable(keys.sim_scene, self._on_scene)
        self.q_reset = session.declare_queryable(keys.sim_reset, self._on_reset)
        self.q_control = session.declare_queryable(keys.sim_control, self._on_control)
        self.token = session.liveliness().declare_token(keys.alive("sim"))
        self.rejected = 0
        self.last_rejection = ""
        self.deadline_misses = 0
        self.shutdown = False
        self.state = pb.SIM_STATE_IDLE
        self.mode = pb.TIMING_MODE_UNSPECIFIED
        self._pending_event = None

    # ------------------------------------------------------------------ queryables (zenoh threads)

    def _ask_main(self, kind: str, request):
        done = threading.Event()
        box: dict = {}
        self.events.put((kind, request, box, done))
        done.wait(60.0)
        return box.get("reply")

    def _on_reset(self, query: zenoh.Query) -> None:
        reply = pb.ResetReply()
        try:
            req = pb.ResetRequest.FromString(query.payload.to_bytes() if query.payload else b"")
            result = self._ask_main("reset", req)
            reply = result if result is not None else pb.ResetReply(ok=False, error="simulator busy")
        except Exception as e:  # decoding errors are the caller's: answer, never crash
            reply = pb.ResetReply(ok=False, error=f"bad reset request: {e}")
        query.reply(self.keys.sim_reset, reply.SerializeToString())

    def _on_push(self, query: zenoh.Query) -> None:
        """A push whose answer names the tick it starts at: the main thread takes it at its next tick."""
        if self.state != pb.SIM_STATE_RUNNING:
            reply = pb.PushReply(ok=False, error="the simulator is not running a scenario")
        else:
            box: dict = {}
            done = threading.Event()
            self.push_inbox.put((query.payload.to_bytes() if query.payload else b"", (box, done)))
            # One control tick in real time; a lockstep run may wait on its controllers for longer.
            done.wait(2.0)
            reply = box.get("reply") or pb.PushReply(ok=False, error="the simulator did not take the push in time")
        query.reply(self.keys.sim_push, reply.SerializeToString())

    def _on_scene(self, query: zenoh.Query) -> None:
        query.reply(self.keys.sim_scene, self.sim.scenario.SerializeToString())

    def _on_control(self, query: zenoh.Query) -> None:
        try:
            req = pb.SimControlRequest.FromString(query.payload.to_bytes() if query.payload else b"")
        except Exception as e:
            query.reply(self.keys.sim_control, pb.SimControlReply(ok=False, error=str(e)).SerializeToString())
            return
        self.events.put(("control", req, None, None))
        query.reply(self.keys.sim_control, pb.SimControlReply(ok=True).SerializeToString())

    # ------------------------------------------------------------------ main thread

    def serve(self) -> None:
        """Waits for resets and runs them until shut down."""
        log.info("simulator ready on %s", self.keys.sim_reset)
        while not self.shutdown:
            if self.state == pb.SIM_STATE_RUNNING:
                self._run()
                continue
            if self._pending_event is not None:
                event, self._pending_event = self._pending_event, None
            else:
                try:
                    event = self.events.get(timeout=0.5)
                except queue.Empty:
                    continue
            self._handle_event(event, running=False)

    def _handle_event(self, event, running: bool) -> None:
        kind, req, box, done = event
        if kind == "control":
            if req.action == pb.SimControlRequest.ACTION_SHUTDOWN:
                self.shutdown = True
            if running and req.action in (pb.SimControlRequest.ACTION_STOP, pb.SimControlRequest.ACTION_SHUTDOWN):
                raise RunEnded(pb.SIM_STATE_STOPPED)
            return
        if kind == "reset":
            if running:
                # End the current run first (its final status goes out), then take the reset.
                self._pending_event = event
                raise RunEnded(pb.SIM_STATE_STOPPED)
            try:
                if req.mode not in (pb.TIMING_MODE_LOCKSTEP, pb.TIMING_MODE_REAL_TIME):
                    raise ValueError("mode must be LOCKSTEP or REAL_TIME")
                self.sim.reset(req.scenario)
                self.pub_scene.put(req.scenario.SerializeToString())
                self.mode = req.mode
                self.state = pb.SIM_STATE_RUNNING
                box["reply"] = pb.ResetReply(ok=True, control_decimation=self.sim.decimation, physics_dt_s=self.sim.dt)
                log.info(
                    "reset to scenario %r (%s)",
                    req.scenario.name,
                    "lockstep" if self.mode == pb.TIMING_MODE_LOCKSTEP else "real time",
                )
            except Exception as e:
                box["reply"] = pb.ResetReply(ok=False, error=str(e))
            finally:
                done.set()

    def _publish_status(self, state: int, error: str = "") -> None:
        st = pb.SimStatus(
            state=state,
            error=error,
            mode=self.mode,
            rejected_commands=self.rejected,
            last_rejection=self.last_rejection,
            deadline_misses=self.deadline_misses,
            wall_s=time.perf_counter() - self.t_start,
            pushes_applied=self.sim.pushes_applied,
        )
        st.header.tick = self.sim.tick
        st.header.sim_time_s = self.sim.sim_time_s
        # While running: the round trips since the previous status (bounded work at 1 Hz however long
        # the run); the final status covers the whole run.
        final = state != pb.SIM_STATE_RUNNING
        recent = self.rtt_s[self._rtt_reported :]
        percentile_stats(self.rtt_s if final else recent, st.command_round_trip)
        self._rtt_reported = len(self.rtt_s)
        if self.mode == pb.TIMING_MODE_REAL_TIME:
            # A real-time run may last for days: keep only what the next status reports.
            st.command_round_trip_samples_us.extend(x * 1e6 for x in recent)
            del self.rtt_s[: self._rtt_reported]
            self._rtt_reported = 0
        self.pub_status.put(st.SerializeToString())

    def _reject(self, why: str) -> None:
        self.rejected += 1
        self.last_rejection = why
        log.warning("rejected joint command on %s: %s", self.keys.joint_cmd, why)

    def _drain_pushes(self) -> None:
        while True:
            try:
                raw, answer = self.push_inbox.get_nowait()
            except queue.Empty:
                return
            reply = pb.PushReply()
            try:
                push = pb.PushCommand.FromString(raw)
                tick = self.sim.add_push(push)
                reply = pb.PushReply(ok=True, id=push.id, start_tick=tick, start_time_s=tick * self.sim.control_dt)
                log.info(
                    "push %s %s N for %.3f s starts at tick %d",
                    push.id,
                    [push.force_world_n.x, push.force_world_n.y, push.force_world_n.z],
                    push.duration_s,
                    tick,
                )
            except Exception as e:
                reply = pb.PushReply(ok=False, error=str(e))
                log.warning("rejected push: %s", e)
            if answer is not None:
                box, done = answer
                box["reply"] = reply
                done.set()

    def _run(self) -> None:
        self.rtt_s: list[float] = []
        self._rtt_reported = 0
        self.rejected, self.last_rejection, self.deadline_misses = 0, "", 0
        self.t_start = time.perf_counter()
        try:
            if self.mode == pb.TIMING_MODE_LOCKSTEP:
                self._run_lockstep()
            else:
                self._run_realtime()
            self.state = pb.SIM_STATE_FINISHED
            self._publish_status(pb.SIM_STATE_FINISHED)
        except RunEnded as e:
            self.state = e.state
            if e.error:
                log.error("run ended: %s", e.error)
            self._publish_status(e.state, e.error)
        # Anything queued for the old run is stale now.
        while self.sub_cmd.try_recv() is not None:
            pass

    def _check_events(self) -> None:
        while True:
            try:
                event = self.events.get_nowait()
            except queue.Empty:
                return
            self._handle_event(event, running=True)

    def _publish_observers(self, truth: "pb.GroundTruth", lidar: "pb.LidarScan") -> None:
        """Truth and (when due) LiDAR for the current tick."""
        sim = self.sim
        sim.truth(truth)
        truth.publish_unix_time_s = time.time()
        self.pub_truth.put(truth.SerializeToString())
        if sim.lidar_due():
            sim.lidar(lidar)
            self.pub_lidar.put(lidar.SerializeToString())

    def _run_lockstep(self) -> None:
        sim, cfg = self.sim, self.cfg
        sensors, truth, lidar = pb.SensorFrame(), pb.GroundTruth(), pb.LidarScan()
        n_ticks = sim.ticks_for(sim.scenario.duration_s)
        status_every = max(1, round(cfg.status_period_s / sim.control_dt))
        for k in range(n_ticks):
            self._check_events()
            self._drain_pushes()
            # Sensors first: truth and LiDAR are built and sent while the controllers compute.
            sim.sensor_frame(sensors)
            payload = sensors.SerializeToString()
            t0 = time.perf_counter()
            self.pub_sensors.put(payload)
            self._publish_observers(truth, lidar)
            cmd = self._await_command(k, payload, t0)
            self.rtt_s.append(time.perf_counter() - t0)
            sim.advance(cmd)
            if k % status_every == 0:
                self._publish_status(pb.SIM_STATE_RUNNING)
        sim.truth(truth)
        self.pub_truth.put(truth.SerializeToString())

    def _wake_lockstep_wait(self) -> None:
        """Watchdog: while the main thread waits for a command, wake it every lockstep_resend_s."""
        period = self.cfg.lockstep_resend_s
        last_wake = 0.0
        while not self._closed.wait(period / 4):
            since = self._waiting_since
            now = time.perf_counter()
            if since is not None and now - since >= period and now - last_wake >= period:
                last_wake = now
                try:
                    self.session.put(
                        self.keys.joint_cmd, b"", attachment=WAKE, allowed_destination=zenoh.Locality.SESSION_LOCAL
                    )
                except Exception:  # the session is closing
                    return

    def close(self) -> None:
        self._closed.set()

    def _await_command(self, k: int, payload: bytes, t_sent: float) -> MotorCommand:
        cfg = self.cfg
        deadline = t_sent + cfg.lockstep_timeout_s
        next_resend = t_sent + cfg.lockstep_resend_s
        self._waiting_since = t_sent
        try:
            spin_until = t_sent + cfg.lockstep_spin_us * 1e-6
            while True:
                sample = self.sub_cmd.try_recv()
                if sample is None:
                    if time.perf_counter() < spin_until:
                        os.sched_yield()
                        continue
                    sample = self.sub_cmd.recv()
                if sample.attachment is not None and sample.attachment.to_bytes() == WAKE:
                    now = time.perf_counter()
                    if now >= deadline:
                        raise RunEnded(pb.SIM_STATE_ERROR, self._silence_error(k))
                    if now >= next_resend:
                        self.pub_sensors.put(payload)
                        next_resend = now + cfg.lockstep_resend_s
                    self._check_events()
                    continue
                try:
                    msg = pb.JointCommand.FromString(sample.payload.to_bytes())
                    if msg.header.tick < k:
                        continue  # an answer to a re-sent tick
                    if msg.header.tick > k:
                        raise InvalidCommand(f"header.tick = {msg.header.tick} is ahead of the simulator (tick {k})")
                    return MotorCommand.from_proto(msg, self.sim.njoints)
                except Exception as e:
                    self._reject(str(e))
                    raise RunEnded(
                        pb.SIM_STATE_ERROR,
                        f"lockstep: invalid joint command on {self.keys.joint_cmd} for tick {k}: {e}",
                    ) from e
        finally:
            self._waiting_since = None

    def _silence_error(self, k: int) -> str:
        alive = set()
        try:
            for reply in self.session.liveliness().get(self.keys.alive_all(), timeout=1.0):
                if reply.ok is not None:
                    alive.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        except Exception:
            pass
        state = "alive but silent" if "control" in alive else "not alive"
        return (
            f"lockstep: no joint command for tick {k} on {self.keys.joint_cmd} within "
            f"{self.cfg.lockstep_timeout_s:.1f} s: service 'control' is {state} "
            f"(alive: {', '.join(sorted(alive)) or 'none'})"
        )

    def _run_realtime(self) -> None:
        # The round trip of each tick is stamped where the command arrives (a zenoh thread), not where
        # the loop next looks (up to a tick later). The stamp subscriber lives for this run only.
        sent_at: dict[int, float] = {}

        def stamp(sample: zenoh.Sample) -> None:
            now = time.perf_counter()
            try:
                tick = pb.JointCommand.FromString(sample.payload.to_bytes()).header.tick
            except Exception:
                return
            t0 = sent_at.pop(tick, None)
            if t0 is not None:
                self.rtt_s.append(now - t0)

        stamps = self.session.declare_subscriber(self.keys.joint_cmd, stamp)
        try:
            self._run_realtime_loop(sent_at)
        finally:
            stamps.undeclare()

    def _run_realtime_loop(self, sent_at: dict[int, float]) -> None:
        sim, cfg = self.sim, self.cfg
        sensors, truth, lidar = pb.SensorFrame(), pb.GroundTruth(), pb.LidarScan()
        status_every = max(1, round(cfg.status_period_s / sim.control_dt))
        stale_ticks = cfg.realtime_command_deadline_s / sim.control_dt
        cmd: MotorCommand | None = None
        next_t = time.perf_counter()
        k = 0
        while True:
            self._check_events()
            self._drain_pushes()
            sim.sensor_frame(sensors)
            sent_at[sim.tick] = time.perf_counter()
            sent_at.pop(sim.tick - 500, None)  # ticks never answered (deadline misses) do not pile up
            self.pub_sensors.put(sensors.SerializeToString())
            self._publish_observers(truth, lidar)
            while True:
                sample = self.sub_cmd.try_recv()
                if sample is None:
                    break
                if sample.attachment is not None and sample.attachment.to_bytes() == WAKE:
                    continue
                try:
                    cmd = MotorCommand.from_proto(pb.JointCommand.FromString(sample.payload.to_bytes()), sim.njoints)
                except Exception as e:
                    self._reject(str(e))  # keep running on the last valid command
            stale = cmd is None or (k - cmd.tick) > stale_ticks
            if stale and k > 0:
                self.deadline_misses += 1
            sim.advance(cmd, damping_only=stale)
            if k % status_every == 0:
                self._publish_status(pb.SIM_STATE_RUNNING)
            k += 1
            next_t += sim.control_dt
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.25:
                next_t = time.perf_counter()  # fell far behind (machine stall): resynchronise
