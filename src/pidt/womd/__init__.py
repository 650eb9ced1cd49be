"""WOMD tf.Example reader: TFRecord framing with CRC checks and the scenario parser."""

from pidt.womd.reader import (  # noqa: F401
    ParsedScenario,
    ScenarioFormatError,
    SkipReport,
    empty_paths,
    expand_paths,
    parse_example,
    read_scenarios,
    stack_scenarios,
)
from pidt.womd.tfrecord import RecordError, frame, iter_records, write_records  # noqa: F401
