"""The metrics other Waymax-based benchmarks report, beside the paper's.

- `intention`: the SDC's intention class from its log (LatentDriver's breakdown).
- `score`: arrival rates AR_x and mAR (LatentDriver), the aggregate score (nuPlan style).
- `collision`: at-fault collisions; `ttc`: time to collision;
  `comfort`: acceleration, jerk and yaw bounds; `rules`: red-light running and
  driving-direction compliance.
- `summary.field_summary`: all of them for one episode, inside the evaluation's jit.
Waymax's own route metrics (sdc_progression, sdc_off_route, sdc_wrongway) are
simulator metrics: pidt.sim.route.  Definitions and thresholds: docs/metrics.md.
"""

from pidt.fieldmetrics.intention import CLASSES, LABELS  # noqa: F401
from pidt.fieldmetrics.summary import NOT_PERCENT, field_keys, field_summary  # noqa: F401
