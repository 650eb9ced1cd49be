# The pidt pipeline. Each stage runs `python stages/<name>.py` from the
# repository root and declares the params.yaml keys it reads, so DVC re-runs
# exactly the stages an edit affects. Stages are added by later issues.
stages: {}
