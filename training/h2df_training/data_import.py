"""A logged test-bench file of the public H2DF data as a rosbag2 MCAP bag of ``EngineCycle`` messages.

One message per aligned sample of :func:`h2df_training.engine_data.read_test_file`
(row filter and one-row alignment applied there), in message units, on
``/h2df/engine_cycle``. ``cycle`` is the sample's row index t in the file and
the header stamp (and log time) is the end of that cycle, ``(t + 1) *
CYCLE_TIME_S`` after the start of the log (the files carry no wall-clock time).
The bag's ``custom_data`` states the source file, its sha256, the row filter,
the alignment and any correction of the reading, so that a reader of the bag
knows what was done to the data.
"""

from __future__ import annotations

import pathlib

from h2df_common.artifact import file_sha256
from h2df_common.bag import BagWriter
from h2df_common.msgtypes import message_class
from h2df_common.signals import ACTUATOR_FIELDS, CYCLE_TIME_S, OUTPUT_FIELDS
from h2df_common.stamps import stamp_from_ns
from h2df_common.topics import ENGINE_CYCLE_TOPIC

from h2df_training.engine_data import ALIGNMENT, ROW_FILTER, read_test_file

ENGINE_CYCLE_TYPE = "h2df_msgs/msg/EngineCycle"


def import_test_file(source: str | pathlib.Path, bag_dir: str | pathlib.Path, limit: int | None = None) -> int:
    """Write the aligned samples of ``source`` (e.g. ``Test_502_NoPress.mat``) into the new bag ``bag_dir``.

    ``limit`` keeps only the first ``limit`` samples (for tests). Returns the
    number of messages written. Raises ``FileExistsError`` if ``bag_dir``
    exists (nothing is overwritten), and the ``FileNotFoundError`` or
    ``ValueError`` of :func:`read_test_file` for a missing or wrong file;
    in every case before anything is written.
    """
    source, bag_dir = pathlib.Path(source), pathlib.Path(bag_dir)
    if bag_dir.exists():
        raise FileExistsError(f"{bag_dir} exists; choose a new bag directory (nothing is overwritten)")
    cycles = read_test_file(source)
    count = len(cycles) if limit is None else min(limit, len(cycles))

    EngineCycle = message_class(ENGINE_CYCLE_TYPE)
    Header = message_class("std_msgs/msg/Header")
    custom_data = {
        "source_file": source.name,
        "source_sha256": file_sha256(source),
        "row_filter": ROW_FILTER,
        "alignment": ALIGNMENT,
        "cycle": "row index t of the sample in the source file; stamp = (t + 1) * cycle time after the log start",
        "samples": str(count),
    }
    if cycles.corrections:
        custom_data["corrections"] = "; ".join(cycles.corrections)
    frame_id = source.stem
    with BagWriter(bag_dir, custom_data) as bag:
        bag.add_topic(ENGINE_CYCLE_TOPIC, ENGINE_CYCLE_TYPE)
        for i in range(count):
            row = int(cycles.row[i])
            stamp_ns = round((row + 1) * CYCLE_TIME_S * 1e9)
            safety_stops = ((EngineCycle.SAFETY_STOP_LEVEL1 if cycles.safety_stop_level1[i] else 0)
                            | (EngineCycle.SAFETY_STOP_LEVEL2 if cycles.safety_stop_level2[i] else 0))
            message = EngineCycle(
                header=Header(stamp=stamp_from_ns(stamp_ns), frame_id=frame_id),
                cycle=row, source=EngineCycle.SOURCE_IMPORT,
                **{field: float(v) for field, v in zip(OUTPUT_FIELDS, cycles.outputs[i])},
                **{field: float(v) for field, v in zip(ACTUATOR_FIELDS, cycles.actuation[i])},
                engine_speed_rpm=float(cycles.engine_speed_rpm[i]),
                h2_energy_share_pct=float(cycles.h2_energy_share_pct[i]),
                ca50_deg=float(cycles.ca50_deg[i]),
                load_request_valid=False, load_request_imep_bar=float("nan"),
                # every kept row passed the filter mabx_Control_Mode == 2: random excitation was on
                status_flags=EngineCycle.STATUS_EXCITATION_ACTIVE,
                safety_stop_flags=safety_stops,
            )
            bag.write(ENGINE_CYCLE_TOPIC, stamp_ns, message)
    return count
