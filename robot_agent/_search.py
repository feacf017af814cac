"""The search of a robot without a pose (:class:`Search`): at start, or lost, until it commits to a place.

The agent makes one when a robot that has no pose to trust gets a frame, and drops it once the
search commits (the filter starts at the place) or an operator's hint restarts the filter. It
holds the hypotheses (:class:`._hypotheses.Places`) and the exploratory motion
(:class:`._hypotheses.Exploration`), and decides what to ask about each frame
(:meth:`Search.on_frame`). It keeps the view of its last turn in place (:class:`._turn.TurnCapture`:
the frames since the body last moved away, at most a turn back). When it needs places (none yet,
or none that holds) it turns in place until that view covers ``relocalize.turn_deg`` and asks one
global search with the view stitched into one panoramic query (one 70-degree frame often fits
several look-alike rooms; the whole view rarely does); with ``relocalize.ask_at_once`` its first
frame asks already, and the whole view's search follows all the same: the search commits only
after its answer (or the service's refusal of it). The answers' top-K are its places. Each frame then tests each place with a narrowed request of the
view, while the robot turns and moves a little, and a reply to a test weighs its place; once one
place holds the belief for long enough the search commits (:class:`Commit`). A global answer
without a new place makes the next global request wait longer.

A lost robot's own estimate is often still near the truth: it joins the places of the search's
first global answer.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fleet import wire
from fleet.config import Config
from fleet.mapdb import Occupancy
from fleet.query import EdgeQuery

from ._ekf import DelayedEkf
from ._hypotheses import Exploration, Places
from ._query import Camera
from ._recording import Recorder
from ._requests import GLOBAL, Purpose
from ._turn import StitchedQuery, TurnCapture

log = logging.getLogger(__name__)

# ask(query, capture_s, window, purpose, *, top_k=5, stitched=None) -> seq: sends one request about
# ``query`` (captured at ``capture_s``, the owner's time; ``stitched``, a turn's record for the log) and
# returns its seq, by which its reply comes back.
Ask = Callable[..., int]


@dataclass(frozen=True)
class Commit:
    """A search settled: the filter starts at ``pose`` with spread ``std``; ``why`` is the record
    (``stats.commits``, the log's ``/vgm/commit``)."""

    pose: np.ndarray
    std: np.ndarray
    why: dict


class Search:
    """One search (see the module doc).

    Args:
        config: the full configuration (``relocalize``, ``ekf``).
        occupancy: the map's drivable space (a place off it dies).
        time_s: when the search starts.
        robot_id: its name, for what it says.
        lost_filter: the filter that lost its pose (its estimate joins the first global answer's
            places), or None for a robot that never had one.
        recorder: the agent's log (the places after each change).
        cameras: the robot's cameras, and ``width`` the map's panorama width (for the turn's frames).
    """

    def __init__(self, config: Config, occupancy: Occupancy, time_s: float, *, robot_id: str,
                 lost_filter: DelayedEkf | None, recorder: Recorder, cameras: list[Camera], width: int):
        self.config, self.robot_id, self.recorder = config, robot_id, recorder
        self.cameras, self.width = list(cameras), int(width)
        # The frames of the last turn in place, rolling (restarted when the body moves away): once
        # they cover relocalize.turn_deg they go as one global request, and the places are tested
        # with all of them as one query, which tells look-alike rooms apart as a single frame cannot.
        self.view = TurnCapture(config.relocalize, self.cameras, self.width)
        # A commit waits for the answer to a whole view's global search: one frame's places may lack
        # the right one and hold a look-alike room that a whole view, tested there, cannot refute
        # (with ask_at_once alone, 2 of 50 robots on the built-in floor committed to one).
        self.whole_view_answered = config.relocalize.turn_deg <= 0
        self._whole_view_seq: int | None = None  # that search's request, while unanswered
        self.view.moved(time_s, (0.0, 0.0, 0.0), 0.0)
        self.places = Places(config.relocalize, config.ekf, occupancy)
        self.exploration = Exploration(config.relocalize)
        self.started_s = time_s
        self.global_wait_s = 1.0 / config.ekf.request_hz  # grows while global searches give no place
        self.last_global_s = -math.inf
        self._lost_filter = lost_filter
        self._keep_estimate = lost_filter is not None  # until the first global answer
        log.info("%s: searching for its place (%s)", robot_id, "lost" if lost_filter is not None else "no pose")

    # --- motion ----------------------------------------------------------------------------------

    def moved(self, time_s: float, twist, dt: float) -> None:
        """The body moved by ``twist`` (vx, vy, omega) for ``dt`` up to ``time_s``: so did every place."""
        self.places.predict(twist, dt)
        self.exploration.moved(twist, dt)
        self.view.moved(time_s, twist, dt)

    def command(self) -> np.ndarray:
        """The exploratory motion now."""
        # Standing still it would see the same view, often one that cannot tell the places
        # apart, forever: it turns in place and moves a little where every place says it is free.
        return self.exploration.command(self.places)

    # --- what to ask: the search's policy, all of it here -------------------------------------------

    def on_frame(self, time_s: float, frames: list[EdgeQuery | None], query: EdgeQuery | None, ask: Ask, *,
                 can_ask: bool = True) -> None:
        """What the search asks about the frame captured at ``time_s``, through ``ask``: ``frames`` is
        each camera's query (None below the edge rule), ``query`` all of them as one (None: no edges);
        ``can_ask`` False (requests in flight): the frame only joins the view.

        The frame joins the view of the last turn in place. When the places need a global search
        (none yet, "none of them" holds most of the belief, or no commit ``reseed_s`` after the
        last seeding) and its wait has passed, the view goes as one stitched global request once
        it covers ``relocalize.turn_deg`` (with ``turn_deg`` 0, this frame alone does); until then
        the robot turns in place, and with ``relocalize.ask_at_once`` its very first frame asks
        already, so that places are tested while it turns; the whole view's search is then asked
        anyway, and the search commits only once it is answered. Meanwhile, and otherwise, the view tests
        each live place with a narrowed request. Every request a search sends starts here, and each
        reply comes back through :meth:`on_reply`.
        """
        view, relocalize = self.view, self.config.relocalize
        view.add(time_s, frames)
        view.keep_last_turn()
        if not can_ask:
            return
        wait_over = time_s - self.last_global_s >= self.global_wait_s - 1e-9
        first_whole_view = not self.whole_view_answered and self._whole_view_seq is None and wait_over
        if first_whole_view or (self.places.needs_global(time_s) and wait_over):
            if view.done:
                stitched = view.stitched()
                if stitched is not None:
                    self._ask_global(stitched.query, stitched.capture_time_s, ask, stitched, time_s=time_s)
                    return
            elif query is not None and ((relocalize.ask_at_once and math.isinf(self.last_global_s))
                                        or view.overdue(time_s)):
                # The first frame at once; or a view that does not grow (a base that does not turn,
                # no odometry): single frames, each answer without a new place doubling the wait.
                self._ask_global(query, time_s, ask, time_s=time_s)
                return
            if not view.done and self.exploration.phase != "turn":
                self.exploration.turn_in_place()  # the view needs the rest of a turn in place
        if query is not None and self.places.places:
            if relocalize.turn_deg > 0 and view.frames and view.frames[-1][0] == time_s:
                query = view.stitched().query  # this frame and the turn before it
            self._test_places(query, time_s, ask)

    def _ask_global(self, query: EdgeQuery, capture_s: float, ask: Ask, stitched: StitchedQuery | None = None, *,
                    time_s: float) -> None:
        """One global request; its top-K replies seed the places (:meth:`_seed`)."""
        self.last_global_s = time_s
        seq = ask(query, capture_s, None, GLOBAL, top_k=self.config.relocalize.top_k,
                  stitched=None if stitched is None else stitched.describe())
        if stitched is not None and not self.whole_view_answered:
            self._whole_view_seq = seq
        # The motion since this frame carries its answer's places to now (a turn's newest frame with
        # edges may be a frame or two old: the turn went on through bare ones).
        self.places.frame_sent(seq, turned_since_rad=0.0 if stitched is None else stitched.turned_since_rad)

    def _test_places(self, query: EdgeQuery, capture_s: float, ask: Ask) -> None:
        """A narrowed request around each live place; their replies weigh the places (:meth:`on_reply`)."""
        for place, window in self.places.windows():
            self.places.sent(place, ask(query, capture_s, window, Purpose("place", place.id)))

    # --- replies ---------------------------------------------------------------------------------

    def on_reply(self, purpose: Purpose, seq: int, reply: wire.LocalizeReply, now_s: float, *,
                 tests_pending: bool) -> Commit | None:
        """The reply to the search's request ``seq`` (for ``purpose``), applied at ``now_s``; the
        place to commit to once the last of a frame's tests (``tests_pending`` False) settles one."""
        if purpose.kind == "global":
            self._seed(reply, seq, now_s)
            return None
        self.places.judge(purpose.place_id, seq, reply.status, reply.pose, reply.p_right, reply.covariance)
        return None if tests_pending else self._end_frame(now_s)

    def _seed(self, reply: wire.LocalizeReply, seq: int, now_s: float) -> None:
        if seq == self._whole_view_seq:
            # Answered, commits may come. Refused by a service too busy for it (a whole view's search
            # is seconds on a CPU worker): the places' tests, themselves of the whole view, decide.
            # Another failure (an error, a deadline): it asks again.
            self.whole_view_answered = reply.status in ("ok", "overloaded", "rate_limited")
            self._whole_view_seq = None
        hypotheses = reply.hypotheses if reply.status == "ok" else ()
        # The lost filter went on with the odometry: its pose is now's, as the places are.
        lost = self._lost_filter
        keep = (lost.pose.copy(), lost.pose_covariance.copy()) if self._keep_estimate else None
        added = self.places.seed(hypotheses, now_s, seq=seq, keep=keep)
        self._keep_estimate = False
        # An answer with no new place: the robot turns, so the next view differs, but wait longer
        # each time (ekf.lost_retry_max_s) not to fill the workers with global searches (seconds
        # each on a CPU) that starve the others' tracking; so does a service that says it is
        # overloaded. Another failure (an error, a deadline) is no reason to wait longer.
        if (reply.status == "ok" and not added) or reply.status in ("overloaded", "rate_limited"):
            self.global_wait_s = min(2.0 * self.global_wait_s, self.config.ekf.lost_retry_max_s)
        else:
            self.global_wait_s = 1.0 / self.config.ekf.request_hz
        self.recorder.hypotheses(now_s, self.places)

    def _end_frame(self, now_s: float) -> Commit | None:
        """A frame's tests are all in: the place to commit to, with the record of why, or None."""
        places = self.places
        place = places.end_frame()
        self.recorder.hypotheses(now_s, places)
        if place is None or not self.whole_view_answered:  # its streak goes on until the whole view's answer
            return None
        ranked = places.shares()
        why = {"t_s": round(now_s, 3), "x": float(place.pose[0]), "y": float(place.pose[1]),
               "yaw": float(place.pose[2]), "share": round(places.share_near(place), 4),
               "frames": places.streak,
               "tests": place.tests, "fixes": place.fixes, "places_left": len(ranked),
               "died": places.deaths, "none": round(places.none_weight, 4),
               "searched_s": round(now_s - self.started_s, 3),
               "runner_up": None if len(ranked) < 2 else {"x": float(ranked[1][0].pose[0]),
                                                          "y": float(ranked[1][0].pose[1]),
                                                          "share": round(ranked[1][1], 4)}}
        std = np.sqrt(np.maximum(np.diag(place.covariance), [0.05**2, 0.05**2, 0.02**2]))
        log.info("%s: committed to (%.2f, %.2f, %.2f) after %.1f s: share %.3f for %d frames, %d tests, "
                 "%d places left", self.robot_id, why["x"], why["y"], why["yaw"], why["searched_s"], why["share"],
                 why["frames"], why["tests"], why["places_left"])
        return Commit(place.pose, std, why)
