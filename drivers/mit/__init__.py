"""MIT mini-cheetah motor protocol (CubeMars AK, Damiao DM-J): codec, model table, host drive."""
from drivers.mit.codec import (
    Clamped,
    MitCommand,
    MitEncodeError,
    MitRanges,
    MitReply,
    MitSpecial,
    ReplyFlavour,
    classify,
    decode_command,
    decode_reply,
    encode_command,
    encode_command_checked,
    encode_reply,
    float_to_uint,
    special_frame,
    uint_to_float,
)
from drivers.mit.drive import MitBus
from drivers.mit.models import MitMotor, MotorModel, UnknownMotorModelError, load_models, model, ranges_for_model, reply_flavour_for_model, resolve_ranges

__all__ = [
    "Clamped", "MitBus", "MitCommand", "MitEncodeError", "MitMotor", "MitRanges", "MitReply", "MitSpecial",
    "MotorModel", "ReplyFlavour", "UnknownMotorModelError", "classify", "decode_command", "decode_reply",
    "encode_command", "encode_command_checked", "encode_reply", "float_to_uint", "load_models", "model",
    "ranges_for_model", "reply_flavour_for_model", "resolve_ranges", "special_frame", "uint_to_float",
]
