"""Goal by image: the paper's goal image I_g -> its room r (Dijkstra's target) and a goal view.

RoomNet on the single goal image (``classify_image``: both memories hold only that image) ranks
the rooms; matching I_g against every room's stored images *confirms* the rooms whose best m_s
reaches ``m_s_min``. The confirmed room with the best m_s is the goal room, unless other
confirmed rooms match comparably well (``COMPARABLE``: look-alike aisles): then RoomNet's ranking
picks among them. Matching discriminates better than one frame of RoomNet without its memories,
but cannot tell twins apart. Without RoomNet the best view wins.

A room's images are those the mapping robot saw *in* it (exemplars and the transit images taken
there, ``TopoMap.room_images``): a picture shows the place where it was taken, so a doorway view
seen from the aisle is an aisle goal even though it shows the next room. An image that confirms
no room is refused with ``GoalError`` naming the best candidate and its score, before the robot
moves. A goal can also be a map image id (``goal_from_map_image``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from app.log import get_logger
from app.topomap import MapError, TopoMap
from hal.types import UInt8Image

log = get_logger(__name__)

__all__ = [
    "Goal",
    "GoalError",
    "RoomClassifier",
    "RoomScore",
    "SetMatcher",
    "goal_from_map_image",
    "resolve_goal",
]

DEFAULT_M_S_MIN = 0.1  # navigator.goal_m_s_min's default
ROOMNET_SURE = 0.9  # RoomNet's probability above which its room must be the one matching confirms
COMPARABLE = 0.8  # rooms whose best m_s is at least this fraction of the best room's are a tie for RoomNet


class GoalError(ValueError):
    """The goal cannot be used (matches no room, unknown image, bad picture); says why."""


@dataclass(frozen=True, slots=True)
class RoomScore:
    """How well the goal image matched one room: the best m_s over its images and that view."""

    room: str
    m_s: float
    view: str | None  # None when the room has no stored image
    roomnet_p: float | None  # RoomNet's probability for the room (None without RoomNet)


@dataclass(frozen=True, slots=True)
class Goal:
    """Where the mission ends: the goal room, the stored view that confirmed it, and I_g itself.

    ``score`` is m_s of the goal image against ``view`` (1.0 for a map image goal). ``image`` is
    the user's picture (the final approach may match it rather than the stored view).
    """

    room: str
    view: str
    score: float
    source: Literal["image", "map image"]
    image: UInt8Image | None = field(default=None, repr=False, compare=False)
    roomnet_p: float | None = None
    candidates: tuple[RoomScore, ...] = ()  # the rooms examined, in the order they were


class RoomClassifier(Protocol):
    """What goal resolution needs of RoomNet (``app.perception.Perception`` is one)."""

    @property
    def rooms(self) -> Sequence[str]: ...

    def classify_image(self, rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]: ...


class SetScore(Protocol):
    @property
    def best_index(self) -> int: ...

    @property
    def m_s(self) -> float: ...


class SetMatcher(Protocol):
    """What goal resolution needs of the matcher (``app.matching.FeatureMatcher`` is one)."""

    def describe(self, image: npt.NDArray[np.uint8]) -> Any: ...

    def match_set(self, query: Any, transit_set: list[Any]) -> SetScore: ...


def resolve_goal(
    image_rgb: npt.NDArray[np.uint8],
    topomap: TopoMap,
    perception: RoomClassifier | None,
    matcher: SetMatcher,
    *,
    m_s_min: float = DEFAULT_M_S_MIN,
) -> Goal:
    """The goal room and view of a picture; ``GoalError`` when no room confirms it."""
    image = _checked(image_rgb)
    if not topomap.rooms:
        raise GoalError("the map has no rooms")
    query = matcher.describe(image)
    if getattr(query, "count", None) == 0:
        raise GoalError("the goal image has no features to match (blank, dark or badly blurred?)")
    ranking, probs = _ranking(image, topomap, perception)
    features: dict[str, Any] = {}  # image id -> the matcher's description, computed once
    scores: list[RoomScore] = []  # in RoomNet's ranking (map order without RoomNet)
    for room in ranking:
        ids = [img.id for img in topomap.room_images(room)]
        if not ids:
            scores.append(RoomScore(room, 0.0, None, probs.get(room)))
            continue
        for i in ids:
            if i not in features:
                features[i] = matcher.describe(topomap.image(i))
        result = matcher.match_set(query, [features[i] for i in ids])
        scores.append(RoomScore(room, float(result.m_s), ids[result.best_index], probs.get(room)))
    confirmed = [s for s in scores if s.m_s >= m_s_min and s.view is not None]
    if not confirmed:
        top = max(scores, key=lambda s: s.m_s)
        msg = (
            f"the goal image matches no room of the map: best candidate {top.room}"
            + (f" (view {top.view})" if top.view else "")
            + f" with m_s {top.m_s:.3f} < {m_s_min} (navigator.goal_m_s_min); "
            "take the picture in a mapped place, or give a map image id"
        )
        log.warning("goal_rejected", best_room=top.room, best_view=top.view, m_s=top.m_s, m_s_min=m_s_min)
        raise GoalError(msg)
    best = max(confirmed, key=lambda s: s.m_s)  # the first on ties
    sure = scores[0]
    if sure.roomnet_p is not None and sure.roomnet_p >= ROOMNET_SURE and best.room != sure.room:
        # RoomNet is sure of one room, matching finds the picture only in another: a look-alike
        # (a poster, a shelf) elsewhere. Sending the robot to either room would be a guess.
        msg = (
            f"the goal image is ambiguous: RoomNet puts it in {sure.room} (p {sure.roomnet_p:.2f}) "
            f"but matching confirms it only in {best.room} (m_s {best.m_s:.3f}; "
            f"{sure.room}: {sure.m_s:.3f}); "
            "take the picture where more of the place is in view, or give a map image id"
        )
        log.warning("goal_ambiguous", roomnet_room=sure.room, matched_room=best.room, m_s=best.m_s)
        raise GoalError(msg)
    if perception is not None:
        # Matching discriminates; where rooms match comparably well (look-alike aisles), RoomNet's
        # ranking picks among them.
        best = next(s for s in confirmed if s.m_s >= COMPARABLE * best.m_s)
        if best.room != scores[0].room:
            log.info("goal_roomnet_overruled", roomnet_room=scores[0].room, room=best.room, m_s=best.m_s)
    assert best.view is not None
    goal = Goal(best.room, best.view, best.m_s, "image", image, best.roomnet_p, tuple(scores))
    log.info(
        "goal_resolved",
        room=goal.room,
        view=goal.view,
        m_s=round(goal.score, 4),
        roomnet_p=goal.roomnet_p,
        rooms_matched=len(scores),
    )
    return goal


def goal_from_map_image(topomap: TopoMap, image_id: str) -> Goal:
    """A goal given as a stored image: its room is the room it was seen in."""
    meta = topomap.graph.images.get(image_id)
    if meta is None:
        some = ", ".join(sorted(topomap.graph.images)[:5])
        raise GoalError(
            f"unknown map image {image_id!r} (the map has {len(topomap.graph.images)} images"
            + (f", e.g. {some})" if some else ")")
        )
    try:
        pixels: UInt8Image | None = topomap.image(image_id)
    except MapError:
        pixels = None  # the pixels are not at hand: the final approach uses the view by id
    log.info("goal_resolved", room=meta.room, view=image_id, m_s=1.0, source="map image")
    return Goal(meta.room, image_id, 1.0, "map image", pixels)


def _checked(image: npt.NDArray[np.uint8]) -> UInt8Image:
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 16:
        raise GoalError(f"the goal image must be an HxWx3 uint8 RGB picture, got {arr.dtype} {arr.shape}")
    return np.ascontiguousarray(arr)


def _ranking(
    image: UInt8Image, topomap: TopoMap, perception: RoomClassifier | None
) -> tuple[list[str], dict[str, float]]:
    """Rooms in the order to try them, and RoomNet's probability of each (empty without RoomNet)."""
    if perception is None:
        return list(topomap.rooms), {}
    rooms = list(perception.rooms)
    if sorted(rooms) != sorted(topomap.rooms):
        raise GoalError(
            f"RoomNet's rooms {rooms} are not the map's rooms {topomap.rooms}: export RoomNet for this map"
        )
    p = np.asarray(perception.classify_image(image), dtype=np.float64).reshape(-1)[: len(rooms)]
    order = sorted(range(len(rooms)), key=lambda i: (-p[i], i))  # the "transit" class is not a room
    return [rooms[i] for i in order], {rooms[i]: float(p[i]) for i in range(len(rooms))}
