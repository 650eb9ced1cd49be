"""Procedurally generated driving scenarios, written as WOMD tf.Example records.

The scene mix follows WOMD's: mostly urban maps dense with junctions (4-way,
T, skewed, offset and multi-lane; signalised with split or protected-left
phases, all-way and two-way stops), in a row along a main road or alone;
straight arterials with side streets, curved roads and freeway merges are
the minority.  About a third of the SDCs turn left or right at a junction,
a sixth are stopped (red lights, stop signs, queues), and the objects around
them are as often parked or standing as moving: IDM traffic with queues at
lights and stop signs, cyclists, parked cars in kerbside bays, on driveways
and in parking lots, pedestrians on the sidewalks.

Modules, in the order a scenario is made:
- `curves`: dense polylines with exact headings (lines, arcs, fillets).
- `maps`: the lane graph and roadgraph data model; `junctions` and `roads`
  build the map kinds (`MAP_KINDS`).
- `routes`: walks in the lane graph, the paths along them, and every legal
  continuation from a lane (for WOMD-style path samples).
- `traffic`: signal schedules and the IDM vehicle model with junction control.
- `scene`: the SDC's role and plan, the traffic around it, parked cars and
  pedestrians, the overlap filter, and the retry that keeps the mix.
- `paths`: the SDC's route paths (WOMD >= 1.3.1 `path_samples/*`): its own
  route on route, the other continuations from its start off route.
- `records`: a scene as a tf.Example with all 72 WOMD v1.2 keys plus the
  route paths; the split files.

Guarantees for the logged SDC, by construction (tests/womd/test_synth.py
checks them with pidt.sim's metrics): valid at all 91 steps, box yaw equal to
the velocity heading (the path heading when stopped), |acceleration| <= 5.5
m/s^2, path curvature <= 1/8 1/m plus a lane-keeping wander of < 0.01 1/m,
at least ~0.5 m between its box and any road edge (right turns concentric
with the kerb), and no other object overlapping it.

Everything is a function of (seed, index): `generate(seed, index)` returns
the same bytes every time.
"""

from pidt.womd.synth.maps import MAP_KINDS, Map, build_map
from pidt.womd.synth.records import (NUM_RG_POINTS, RECORD_SPEC, VALIDATION_OFFSET, generate,
                                     generate_many, record_values, scenario_id, serialize,
                                     serialize_protobuf, split_indices, write_split)
from pidt.womd.synth.routes import continuations
from pidt.womd.synth.scene import Scene, build_scene, drop_overlapping, sdc_behaviour

__all__ = ["MAP_KINDS", "Map", "build_map", "NUM_RG_POINTS", "RECORD_SPEC", "VALIDATION_OFFSET",
           "generate", "generate_many", "record_values", "scenario_id", "serialize",
           "serialize_protobuf", "split_indices", "write_split", "continuations", "Scene",
           "build_scene", "drop_overlapping", "sdc_behaviour"]
