"""The bench <-> MCU link: wire protocol, streaming decoder, transports, fault injection.

docs/protocol.md is the spec; firmware/core/hil_proto.c is the firmware's implementation.
Both codecs' message layouts come from one table, messages.py (protogen.py writes the C).
"""

from hil_bench.link.checks import check_actuate, check_hello, check_status
from hil_bench.link.faults import FaultConfig, FaultCounts, FaultyTransport
from hil_bench.link.link import Link
from hil_bench.link.protocol import (
    DEFAULT_BAUD,
    MAX_WIRE,
    PROTOCOL_VERSION,
    Actuate,
    DecodeCounts,
    ErrorCode,
    ErrorEvent,
    Flag,
    Frame,
    FrameError,
    Hello,
    HelloRequest,
    Message,
    MsgType,
    Sensor,
    Status,
    StatusRequest,
    Stop,
    StreamDecoder,
    crc16,
    decode_frame,
    encode_frame,
    wire_len,
    wire_time_s,
)
from hil_bench.link.stats import LinkStats, RttTracker, SeqTracker, format_report
from hil_bench.link.transport import FdTransport, PtyPair, open_transport, read_available

__all__ = [
    "DEFAULT_BAUD",
    "MAX_WIRE",
    "PROTOCOL_VERSION",
    "Actuate",
    "DecodeCounts",
    "ErrorCode",
    "ErrorEvent",
    "FaultConfig",
    "FaultCounts",
    "FaultyTransport",
    "FdTransport",
    "Flag",
    "Frame",
    "FrameError",
    "Hello",
    "HelloRequest",
    "Link",
    "LinkStats",
    "Message",
    "MsgType",
    "PtyPair",
    "RttTracker",
    "SeqTracker",
    "Sensor",
    "Status",
    "StatusRequest",
    "Stop",
    "StreamDecoder",
    "check_actuate",
    "check_hello",
    "check_status",
    "crc16",
    "decode_frame",
    "encode_frame",
    "format_report",
    "open_transport",
    "read_available",
    "wire_len",
    "wire_time_s",
]
