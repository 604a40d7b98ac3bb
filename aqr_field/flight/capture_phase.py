"""The capture phase of ``capture.policy: dqn``: the DQN on a 5x5 subgrid over the region.

Mirrors the training environment (``training.capture_env``): the subgrid's cell
centres over the region at capture altitude, start in the centre cell, camera at
nadir, yaw along the rows (north for a north-aligned field, as in training);
N/S/E/W move one subcell, CAPTURE takes a frame. In flight the policy chooses among the
actions that do not waste a step (``allowed_actions``): no move off the subgrid, no
second frame of a subcell; the phase ends early once every subcell has its frame
(``dqn-unmasked`` and ``random`` are the comparison baselines: the DQN without the
mask, and a uniform choice among the allowed actions).
The state (Eq. 2) uses the scout cell under the *filtered* position. A positive
plant framed for the first time gets the orbital inspection (``planning.plan_orbit``,
12 frames) once; frames are committed through the ``DatasetWriter`` and journalled,
so a resumed run skips what is already done.

Frames are committed off the flight loop (``FrameCommits``): encoded and written on a
worker thread while both drones fly on, the phase's journal entries kept in order
behind the frames they follow.
"""

from __future__ import annotations

import asyncio
import errno
import math
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from aqr_field.dataset.layout import place_split
from aqr_field.field.aqr import frame_aqr
from aqr_field.field.geo import GridMap
from aqr_field.flight.context import RunContext
from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.planning.orbit import OrbitPlan, fixed_mount_passes, plan_orbit
from aqr_field.policy.capture_net import CAPTURE
from aqr_field.policy.capture_state import (
    capture_state_at,
    capture_state_of,
    subcell_counts,
)
from aqr_field.policy.qtable import Region

__all__ = [
    "run_capture",
    "allowed_actions",
    "FrameCommits",
    "ORBIT_TRIGGER_M",
    "MAX_PENDING_FRAMES",
]

_MOVES = ((0, 1), (0, -1), (1, 0), (-1, 0))  # N, S, E, W
ORBIT_TRIGGER_M = 4.0  # a framed positive this close (filtered position) gets its orbit
YAW_SETTLE_DEG = 5.0
MAX_PENDING_FRAMES = 16  # frames waiting to be drawn and written before the flight waits
ORBIT_TOL_M = 0.3  # an orbit waypoint counts as reached this near (filtered position)
# the planner keeps this much more than the mission's clearance (the arrival tolerance,
# the overshoot of a stop from 0.5 m/s and the wind), so the true track keeps the clearance
ORBIT_MARGIN_M = 0.6


def allowed_actions(
    sub: tuple[int, int], captured: set[tuple[int, int]], n_cols: int, n_rows: int
) -> np.ndarray:
    """The actions that do not waste a step in flight: moves that stay on the subgrid, and
    CAPTURE where this subcell has no frame yet.

    The paper's 10-d state cannot tell a first frame from a repeat (``docs/training.md``),
    so an unmasked policy photographs one spot over and over; a drone should not.
    """
    allowed = np.zeros(len(_MOVES) + 1, dtype=bool)
    for a, (dc, dr) in enumerate(_MOVES):
        allowed[a] = 0 <= sub[0] + dc < n_cols and 0 <= sub[1] + dr < n_rows
    allowed[CAPTURE] = sub not in captured
    return allowed


class FrameCommits:
    """The capture phase's frames, written off the flight loop, journal entries in order.

    A frame is journalled only once its label, image and index line are on disk, and
    every journal entry the phase makes after a frame is written after that frame's
    entry, so the journal never says a step is done before its frame is (a run killed
    with frames in the queue re-takes them on ``--resume``; the dataset's own commit
    protocol drops their half-written files). When more than ``max_pending`` frames
    wait, and when the phase ends or is cancelled, the flight waits for the queue on
    ``Clock.pause_while``: in the simulator the world stands still meanwhile, so the flight
    does not depend on how fast frames are written. JPEG encoding and the fsyncs run
    on one worker thread (both release the GIL). Drawing the simulator's pixels stays
    in the flight loop: the renderer is Python-heavy, and on a thread it only contends
    for the GIL (tried: the demo at 1080p flew at 81x real time that way, 90x in-loop).
    """

    def __init__(self, agent: FlightAgent, ctx: RunContext, max_pending: int = MAX_PENDING_FRAMES):
        self.agent, self.ctx, self.max_pending = agent, ctx, max_pending
        self._queue: asyncio.Queue = asyncio.Queue()
        self._frames: deque[asyncio.Future] = deque()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=f"{agent.name}-frames")
        self._error: BaseException | None = None
        self._task = asyncio.get_running_loop().create_task(
            self._drain(), name=f"{agent.name}-frames"
        )

    def journal(self, ev: str, **fields: Any) -> None:
        """A journal entry, written after every frame queued before it."""
        self._raise()
        self._queue.put_nowait(("event", ev, fields))

    async def frame(self, write: Any, fields: dict) -> None:
        """Queue ``write()`` (commits one frame to the dataset, returns whether it holds
        an image), then its journal entry ``frame`` with ``fields``."""
        self._raise()
        while self._frames and self._frames[0].done():
            self._frames.popleft()
        if len(self._frames) >= self.max_pending:
            await self.agent.clock.pause_while(asyncio.shield(self._frames[0]))
            self._raise()
        done = asyncio.get_running_loop().create_future()
        self._frames.append(done)
        self._queue.put_nowait(("frame", (write, done), fields))

    async def close(self) -> None:
        """Wait until everything queued is on disk and journalled; re-raise a failed write."""
        try:
            if not self._task.done():
                await self.agent.clock.pause_while(asyncio.shield(self._queue.join()))
        finally:
            self._task.cancel()
            self._pool.shutdown(wait=False)
        self._raise()

    def _drop(self, fields: dict, err: OSError) -> None:
        """Journal and count a frame the disk could not hold (ENOSPC, EIO...)."""
        self.ctx.frames_dropped += 1
        self.ctx.journal.write(
            "frame_dropped",
            vehicle=fields["vehicle"],
            frame_id=fields["frame_id"],
            error=f"{type(err).__name__}: {err}",
            time_s=self.agent.clock.now(),
        )

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    async def _drain(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            kind, payload, fields = await self._queue.get()
            try:
                if kind == "event":
                    if self._error is None:  # after a failed frame nothing more is journalled
                        self.ctx.journal.write(payload, **fields)
                    continue
                write, done = payload
                try:
                    if self.ctx.journal.disk_full:  # its reserve given back: no frame is tried
                        raise OSError(errno.ENOSPC, "disk full: the space left is the journal's")
                    if self._error is None:
                        image = await loop.run_in_executor(self._pool, write)
                        record = self.ctx.journal.write("frame", image=image, **fields)
                        self.ctx.frames[fields["frame_id"]] = record
                except OSError as err:  # a full disk: the frame is dropped, the flight goes on
                    self._drop(fields, err)
                except Exception as err:
                    self._error = err
                finally:
                    done.set_result(None)
            finally:
                self._queue.task_done()


def subgrid_centres(
    grid: GridMap, region: Region, n_cols: int, n_rows: int
) -> tuple[np.ndarray, ...]:
    """Field-frame centres (u along columns, v along rows), metres, of the subgrid cells."""
    u0, u1 = region.u0 * grid.width_m, region.u1 * grid.width_m
    v0, v1 = region.v0 * grid.length_m, region.v1 * grid.length_m
    return (
        u0 + (np.arange(n_cols) + 0.5) * (u1 - u0) / n_cols,
        v0 + (np.arange(n_rows) + 0.5) * (v1 - v0) / n_rows,
    )


async def _settle_yaw(agent: FlightAgent, yaw_deg: float, timeout_s: float = 4.0) -> None:
    """Wait until the reported yaw is within 5 deg of ``yaw_deg`` (if yaw is reported)."""
    deadline = agent.clock.now() + timeout_s
    while agent.clock.now() < deadline:
        att = getattr(agent, "attitude", None)
        if att is None:
            await agent.clock.sleep(1.0)  # no attitude: give the turn a second
            return
        if abs((att.yaw_deg - yaw_deg + 180.0) % 360.0 - 180.0) < YAW_SETTLE_DEG:
            return
        await agent.clock.sleep(0.1)


async def take_frame(
    agent: FlightAgent,
    ctx: RunContext,
    commits: FrameCommits,
    frame_id: str,
    source: str,
    subject: tuple[float, float] | None = None,
    **meta: Any,
) -> tuple[float, list[int]]:
    """Capture and label one frame and queue its commit; returns (AQR, positive plant ids).

    ``subject``: the ground point (ENU) the frame is of (the plant visited or orbited);
    the frame's dataset split is its place's (``dataset.layout.place_split``), the
    vehicle's position without one. A frame already committed (a resumed run) is not
    taken again: its AQR and positives come from the journal.
    """
    if frame_id in ctx.frames:
        done = ctx.frames[frame_id]
        return float(done.get("aqr") or 0.0), [int(p) for p in done.get("positives", [])]
    frame = await agent.command_value("capture", agent.vehicle.capture_frame)
    projected = frame.ground_truth_boxes is None
    boxes = frame.ground_truth_boxes if not projected else ctx.project(agent, frame)
    aqr = frame_aqr(boxes)
    where = subject if subject is not None else agent.position[:2]
    split = place_split(agent.grid, where[0], where[1], ctx.writer.val_frac)

    def write() -> bool:
        ctx.writer.write_frame(
            frame.image,
            boxes,
            source=source,
            pose=frame.pose,
            lat=frame.lat_deg,
            lon=frame.lon_deg,
            alt_rel=frame.alt_rel_m,
            time_s=frame.time_s,
            aqr=aqr,
            mission=ctx.mission.name,
            projected=projected,
            frame_id=frame_id,
            split=split,
        )
        return frame.image is not None

    positives = [int(b.plant_id) for b in boxes if b.positive]
    fields = dict(
        vehicle=agent.name,
        frame_id=frame_id,
        source=source,
        aqr=round(aqr, 4),
        boxes=len(boxes),
        positives=positives,
        pose=[
            frame.pose.east_m,
            frame.pose.north_m,
            frame.pose.up_m,
            frame.pose.yaw_deg,
            frame.pose.pitch_deg,
        ],
        filtered=list(agent.position),
        time_s=frame.time_s,
        **meta,
    )
    if "hidden_plants" in frame.meta:  # in view but covered by nearer plants: not labelled
        fields["hidden"] = frame.meta["hidden_plants"]
    await commits.frame(write, fields)
    return aqr, positives


def _plan_plant_orbit(agent: FlightAgent, ctx: RunContext, plant: int) -> OrbitPlan:
    """The orbit around ``plant``: the mission's radius with a gimbal; with a fixed
    camera, each pass at the radius its mount pitch looks at the plant from (none if
    no pass can: a nadir camera)."""
    m, plants = ctx.mission, ctx.plants
    centre = (float(plants.x_m[plant]), float(plants.y_m[plant]))
    height = float(plants.height_m[plant])
    heights = m.orbit_pass_heights(agent.vehicle.altitude_drift_m)
    if agent.fixed_pitch_deg is None:
        passes = [(m.orbit.radius_m, tuple(heights))]
    else:
        fixed = fixed_mount_passes(heights, height / 2, agent.fixed_pitch_deg)
        passes = [(r, (h,)) for h, r in fixed]
    d = np.hypot(np.asarray(plants.x_m) - centre[0], np.asarray(plants.y_m) - centre[1])
    waypoints, dropped, approach = [], [], []
    for radius, heights in passes:
        nbr = np.flatnonzero((d < radius + 3.0) & (d > 1e-6))
        plan = plan_orbit(
            (centre[0], centre[1], 0.0),
            height,
            ctx.subset(nbr),
            radius_m=radius,
            n_azimuths=m.orbit.azimuths,
            pass_alts_m=heights,
            min_clearance_m=m.safety.min_clearance_m + ORBIT_MARGIN_M,
            grid=agent.grid,
            plant_radius_m=float(plants.canopy_radius_m[plant]),  # its own canopy too
        )
        waypoints += plan.waypoints
        dropped += plan.dropped
        approach += plan.approach
    return OrbitPlan(centre, height / 2, waypoints, dropped, approach)


async def point_camera(agent: FlightAgent, pitch_deg: float) -> None:
    """Pitch the gimbal; a camera fixed to the frame stays where it is mounted."""
    if agent.fixed_pitch_deg is None:
        await agent.command("gimbal", lambda: agent.vehicle.set_gimbal_pitch(pitch_deg))


async def orbit_plant(
    agent: FlightAgent,
    ctx: RunContext,
    commits: FrameCommits,
    plant: int,
    return_to: tuple[float, float],
) -> None:
    """The 12-frame orbital inspection around ``plant`` (once per plant)."""

    m = ctx.mission
    plan = _plan_plant_orbit(agent, ctx, plant)
    if not plan.waypoints:
        commits.journal(
            "orbit_skipped",
            vehicle=agent.name,
            plant=plant,
            reason=f"camera fixed at {agent.fixed_pitch_deg:g} deg: no pass keeps it in view",
            time_s=agent.clock.now(),
        )
        ctx.orbited.add(plant)
        return
    agent.phase = "orbit"
    commits.journal(
        "orbit_start",
        vehicle=agent.name,
        plant=plant,
        centre=list(plan.center_enu),
        waypoints=len(plan.waypoints),
        notes=plan.summary(),
        time_s=agent.clock.now(),
    )
    speed = m.speeds.capture_m_s
    for k, wp in enumerate(plan.waypoints):
        fid = f"orbit-p{plant:05d}-w{k:02d}"
        if fid in ctx.frames:
            continue
        await point_camera(agent, wp.pitch_deg)
        for e, n, up in plan.approach[k]:  # over a canopy the straight leg would cut
            up = agent.rel_alt_for_agl(up)  # above the ground where the vehicle rested
            await agent.fly_to(e, n, up, yaw_deg=wp.yaw_deg, tol_m=ORBIT_TOL_M, speed_m_s=speed)
        up = agent.rel_alt_for_agl(wp.up)
        await agent.fly_to(
            wp.east, wp.north, up, yaw_deg=wp.yaw_deg, tol_m=ORBIT_TOL_M, speed_m_s=speed
        )
        await _settle_yaw(agent, wp.yaw_deg)
        await take_frame(
            agent,
            ctx,
            commits,
            fid,
            "orbit",
            subject=tuple(plan.center_enu[:2]),
            plant=plant,
            waypoint=k,
            planned=[wp.east, wp.north, wp.up],
            azimuth_deg=wp.azimuth_deg,
        )
    ctx.orbited.add(plant)
    commits.journal("orbit_done", vehicle=agent.name, plant=plant, time_s=agent.clock.now())
    # climb back to capture altitude above the orbit before going on
    last = plan.waypoints[-1] if plan.waypoints else None
    if last is not None:
        await agent.fly_to(last.east, last.north, m.altitudes.capture_m, tol_m=1.0, speed_m_s=speed)
    await point_camera(agent, -90.0)
    await agent.fly_to(
        return_to[0],
        return_to[1],
        m.altitudes.capture_m,
        yaw_deg=agent.grid.heading_deg,
        tol_m=1.0,
        speed_m_s=speed,
    )
    agent.phase = "capture"


async def run_capture(agent: FlightAgent, ctx: RunContext) -> None:
    """Fly the capture episode (``capture.steps`` steps) over the coordinator's region."""
    m, g = ctx.mission, agent.grid
    agent.phase = "handover"
    # wait at scout altitude over the prior region (clear of everything) for the handover
    prior = ctx.coordinator.prior
    pu, pv = (prior.u0 + prior.u1) / 2 * g.width_m, (prior.v0 + prior.v1) / 2 * g.length_m
    pe, pn = (float(x) for x in g.field_to_enu(pu, pv))
    if ctx.resume.region is None:
        await agent.fly_to(pe, pn, m.altitudes.scout_m, tol_m=2.0, speed_m_s=m.speeds.cruise_m_s)
    source, region = await ctx.coordinator.region_for_capture(
        ctx.resume.region, waited_s=ctx.resume.handover_waited_s
    )
    agent.phase = "capture"
    commits = FrameCommits(agent, ctx)
    try:
        commits.journal(
            "phase",
            vehicle=agent.name,
            phase="capture",
            region_source=source,
            time_s=agent.clock.now(),
        )
        nc, nr = m.capture_grid.cols, m.capture_grid.rows
        us, vs = subgrid_centres(g, region, nc, nr)
        q = ctx.package.qtable
        net = ctx.package.capture
        sub = ctx.resume.capture_sub_cell or (nc // 2, nr // 2)

        def centre(s: tuple[int, int]) -> tuple[float, float]:
            e, n = g.field_to_enu(us[s[0]], vs[s[1]])
            return float(e), float(n)

        alt, speed = m.altitudes.capture_m, m.speeds.capture_m_s
        await agent.fly_to(
            *centre(sub), alt, yaw_deg=agent.grid.heading_deg, tol_m=1.0, speed_m_s=speed
        )
        await point_camera(agent, -90.0)
        captured = set(ctx.resume.captured_sub_cells)
        # capture.state seen: the detection map's positives per subcell (field frame)
        en = ctx.coordinator.detections.positions(positive_only=True)
        du, dv = g.enu_to_field(en[:, 0], en[:, 1]) if len(en) else ([], [])
        detected_per_sub = subcell_counts(
            du, dv, (region.u0 * g.width_m, region.u1 * g.width_m),
            (region.v0 * g.length_m, region.v1 * g.length_m), nc, nr,
        )
        for step in range(ctx.resume.capture_steps_done, m.capture.steps):
            if len(captured) == nc * nr:
                break  # every subcell has its frame: the rest of the budget buys nothing
            cell = agent.cell
            if cell is None:  # filtered position off the grid: the subcell's own scout cell
                cell = (
                    min(int(us[sub[0]] / g.cell_width_m), g.cols - 1),
                    min(int(vs[sub[1]] / g.cell_length_m), g.rows - 1),
                )
            paper = capture_state_at(
                sub[0],
                sub[1],
                cell[0],
                cell[1],
                q.neighbour_max_q(*cell),
                step,
                sub_cols=nc,
                sub_rows=nr,
                cols=q.cols,
                rows=q.rows,
                max_steps=m.capture.steps,
                eps=net.epsilon,
            )
            state = capture_state_of(net.state_kind, paper, captured, detected_per_sub)
            rng = np.random.default_rng([m.sim.seed, 7, step])
            allowed = allowed_actions(sub, captured, nc, nr)
            if m.capture.policy == "random":  # the comparison baseline: any allowed action
                action = int(rng.choice(np.flatnonzero(allowed)))
            else:
                mask = None if m.capture.policy == "dqn-unmasked" else allowed
                action = net.act(state, rng, mask)
            aqr = None
            if action == CAPTURE:
                captured.add(sub)
                aqr, positives = await take_frame(
                    agent, ctx, commits, f"capture-s{step:03d}", "capture", step=step
                )
                here = agent.position
                for p in positives:
                    if p in ctx.orbited or ctx.plants is None:
                        continue
                    if (
                        math.hypot(ctx.plants.x_m[p] - here[0], ctx.plants.y_m[p] - here[1])
                        > ORBIT_TRIGGER_M
                    ):
                        continue
                    await orbit_plant(agent, ctx, commits, p, centre(sub))
            else:
                nxt = (sub[0] + _MOVES[action][0], sub[1] + _MOVES[action][1])
                if 0 <= nxt[0] < nc and 0 <= nxt[1] < nr:
                    sub = nxt
                    await agent.fly_to(
                        *centre(sub),
                        alt,
                        yaw_deg=agent.grid.heading_deg,
                        tol_m=1.0,
                        speed_m_s=speed,
                    )
            commits.journal(
                "capture_step",
                vehicle=agent.name,
                step=step,
                action=int(action),
                sub_cell=list(sub),
                cell=list(cell),
                aqr=aqr,
                time_s=agent.clock.now(),
            )
        commits.journal("phase_done", vehicle=agent.name, phase="capture", time_s=agent.clock.now())
    finally:
        await commits.close()  # every frame on disk and journalled before the phase ends
