"""The WOMD tf.Example feature spec (keys, value kinds and lengths).

Lengths are per record: O object rows, N roadgraph points, L traffic lights,
and the 10 past / 1 current / 80 future steps of the motion dataset.
"""

from __future__ import annotations

import dataclasses

NUM_PAST, NUM_CURRENT, NUM_FUTURE = 10, 1, 80
NUM_STEPS = NUM_PAST + NUM_CURRENT + NUM_FUTURE  # 91
NUM_OBJECTS = 128
NUM_TRAFFIC_LIGHTS = 16
PERIODS = (("past", NUM_PAST), ("current", NUM_CURRENT), ("future", NUM_FUTURE))

STATE_FLOAT_FIELDS = (
    "x", "y", "z", "velocity_x", "velocity_y", "bbox_yaw",
    "length", "width", "height", "speed", "vel_yaw",
)
STATE_INT_FIELDS = ("valid", "timestamp_micros")
TL_FLOAT_FIELDS = ("x", "y", "z")
TL_INT_FIELDS = ("state", "valid", "id")


@dataclasses.dataclass(frozen=True)
class Feature:
    key: str
    kind: str  # "float_list" | "int64_list" | "bytes_list"
    # Length as a function of the record's roadgraph point count n.
    per_point: int = 0  # values per roadgraph point (0 = not per point)
    fixed: int = 0  # fixed length otherwise

    def length(self, num_points: int) -> int:
        return self.per_point * num_points if self.per_point else self.fixed


def feature_spec() -> tuple[Feature, ...]:
    """Every key the reader needs; other keys in a record are ignored."""
    spec = [
        Feature("roadgraph_samples/xyz", "float_list", per_point=3),
        Feature("roadgraph_samples/dir", "float_list", per_point=3),
        Feature("roadgraph_samples/type", "int64_list", per_point=1),
        Feature("roadgraph_samples/id", "int64_list", per_point=1),
        Feature("roadgraph_samples/valid", "int64_list", per_point=1),
        Feature("state/id", "float_list", fixed=NUM_OBJECTS),
        Feature("state/type", "float_list", fixed=NUM_OBJECTS),
        Feature("state/is_sdc", "int64_list", fixed=NUM_OBJECTS),
        Feature("state/tracks_to_predict", "int64_list", fixed=NUM_OBJECTS),
        Feature("state/objects_of_interest", "int64_list", fixed=NUM_OBJECTS),
    ]
    for period, steps in PERIODS:
        for name in STATE_FLOAT_FIELDS:
            spec.append(Feature(f"state/{period}/{name}", "float_list", fixed=NUM_OBJECTS * steps))
        for name in STATE_INT_FIELDS:
            spec.append(Feature(f"state/{period}/{name}", "int64_list", fixed=NUM_OBJECTS * steps))
        for name in TL_FLOAT_FIELDS:
            spec.append(
                Feature(f"traffic_light_state/{period}/{name}", "float_list",
                        fixed=NUM_TRAFFIC_LIGHTS * steps)
            )
        for name in TL_INT_FIELDS:
            spec.append(
                Feature(f"traffic_light_state/{period}/{name}", "int64_list",
                        fixed=NUM_TRAFFIC_LIGHTS * steps)
            )
        spec.append(Feature(f"traffic_light_state/{period}/timestamp_micros", "int64_list",
                            fixed=steps))
    return tuple(spec)


SCENARIO_ID_KEY = "scenario/id"

# The SDC's route paths (WOMD >= 1.3.1; Waymax reads them with
# include_sdc_paths=True): P paths of K points.  Lengths are per record: the
# reader takes P from path_samples/on_route and K from the others; Waymax's
# parse spec (and the synthetic generator) use 45 x 800.
NUM_PATHS, NUM_PATH_POINTS = 45, 800
PATH_KEYS = {  # key -> (kind, values per path point; on_route: per path)
    "path_samples/xyz": ("float_list", 3),
    "path_samples/valid": ("int64_list", 1),
    "path_samples/id": ("int64_list", 1),
    "path_samples/arc_length": ("float_list", 1),
    "path_samples/on_route": ("int64_list", 0),
}
