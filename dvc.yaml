# The pidt pipeline. Each stage runs `python stages/<name>.py` from the
# repository root and declares the params.yaml keys it reads, so DVC re-runs
# exactly the stages an edit affects.
#
# Real WOMD: point data.womd.train / data.womd.validation at your
# tf.Example shards; the synthesize stage's output is then unused, and
# extract reruns because its params changed.
stages:
  synthesize:
    cmd: python stages/synthesize.py
    deps:
      - stages/synthesize.py
      - src/pidt/womd/synth.py
      - src/pidt/womd/features.py
      - src/pidt/womd/tfrecord.py
    params:
      - synth
    outs:
      - data/synth

  extract:
    cmd: python stages/extract.py
    deps:
      - stages/extract.py
      - src/pidt/extract.py
      - src/pidt/records.py
      - src/pidt/scenario_store.py
      - src/pidt/womd
      - data/synth
    params:
      - data
      - extract
    outs:
      - data/scenarios

  rollout:
    cmd: python stages/rollout.py
    deps:
      - stages/rollout.py
      - src/pidt/expert.py
      - src/pidt/obs.py
      - src/pidt/rewards.py
      - src/pidt/episodes.py
      - src/pidt/sim
      - data/scenarios
    params:
      - sim
      - reward
      - obs
      - rollout
    outs:
      - data/expert
