"""Statistics over closed-loop results: what a difference between two policies is worth.

- `paired`: the difference of two policies' event rates on the same scenarios, with a
  bootstrap interval over scenarios (the sampling noise the seed std does not show).
"""

from pidt.stats.paired import PairedDifference, paired_difference, paired_from_rows  # noqa: F401
