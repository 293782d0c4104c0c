"""twotank_msgs — the wire contract between the agents of twotank-lab.

Messages (:mod:`.messages`), key expressions (:mod:`.keys`) and the codec (:mod:`.codec`).
This package imports nothing of ``agents``. ``python -m twotank_msgs schema`` prints the JSON schema.
"""

from . import keys
from .codec import (MAX_BATCH_ITEMS, MAX_BYTES, MAX_BYTES_OF, SCHEMA_VERSION, STREAM_TYPES, BadMessage, BatchDecoder,
                    Decoder, decoder, encode, encode_batch)
from .keys import Stream
from .messages import (
    ALL_MESSAGES,
    AnyMessage,
    Batch,
    Controller,
    Disturbance,
    DisturbanceMetrics,
    Event,
    Levels,
    Message,
    Metrics,
    PlateauMetrics,
    Pump,
    Reference,
)

__all__ = [
    "ALL_MESSAGES", "AnyMessage", "BadMessage", "Batch", "BatchDecoder", "Controller", "Decoder", "Disturbance",
    "DisturbanceMetrics", "Event", "Levels", "MAX_BATCH_ITEMS", "MAX_BYTES", "MAX_BYTES_OF", "Message", "Metrics",
    "PlateauMetrics", "Pump", "Reference", "SCHEMA_VERSION", "STREAM_TYPES", "Stream", "decoder", "encode",
    "encode_batch", "keys",
]
