"""The wire: msgpack codec (openpi's array encoding), message schemas and validation, `Episode`, demo subsampling,
image preparation. numpy + msgpack only, so every robot computer can import it."""

from .codec import DEFAULT_MAX_FRAME_BYTES, DEFAULT_MAX_FRAME_ELEMENTS, packb, unpackb
from .episode import Episode
from .errors import ContextFlowError, ProtocolError, ValidationError
from .images import resize_with_pad, rotate_180, to_channels_last
from .messages import (
    FEATURE_RETARGET,
    FEATURE_RTC,
    OP_KEY,
    OPS,
    PLAIN_OP,
    PROTOCOL,
    REQUEST_ID_KEY,
    Infer,
    Limits,
    Metadata,
    Observation,
    Op,
    RealTimeChunking,
    Reset,
    SetDemo,
    check_protocol,
    error_text,
    make_set_demo,
    op_named,
    parse_episode,
    parse_error_text,
    parse_observation,
    parse_request,
    parse_rtc,
    request_id_of,
)
from .subsample import DemoSpec, frame_indices, sequence_indices, subsample_episode

__all__ = [
    "DEFAULT_MAX_FRAME_BYTES", "DEFAULT_MAX_FRAME_ELEMENTS", "FEATURE_RETARGET", "FEATURE_RTC", "OPS", "OP_KEY", "PLAIN_OP", "PROTOCOL", "REQUEST_ID_KEY",
    "ContextFlowError", "DemoSpec", "Episode", "Infer", "Limits", "Metadata", "Observation", "Op", "ProtocolError",
    "RealTimeChunking", "Reset", "SetDemo", "ValidationError", "check_protocol", "error_text", "frame_indices",
    "make_set_demo", "op_named", "packb", "parse_episode",
    "parse_error_text", "parse_observation", "parse_request", "parse_rtc", "request_id_of", "resize_with_pad", "rotate_180",
    "sequence_indices", "subsample_episode", "to_channels_last", "unpackb",
]
