"""One ``diagnostic_msgs/DiagnosticArray`` from a name, a level, a line of text and a flat dict of values."""

from __future__ import annotations

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def diagnostic_array(stamp: Time, name: str, hardware_id: str, level: bytes, message: str,
                     values: dict[str, object]) -> DiagnosticArray:
    """A ``DiagnosticArray`` with one status; ``values`` become its key-value pairs (floats with 6 digits)."""
    pairs = [KeyValue(key=key, value=f"{value:.6g}" if isinstance(value, float) else str(value))
             for key, value in values.items()]
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id, values=pairs)
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array


def values_of(array: DiagnosticArray) -> dict[str, str]:
    """The key-value pairs of the first status of ``array``, as a dict."""
    return {pair.key: pair.value for pair in array.status[0].values}
