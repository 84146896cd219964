"""Python client of taco's gRPC gain-tuning API (``taco.v1.GainTuner``).

``TacoClient`` wraps the channel and every RPC; the helpers of ``taco_client.messages`` build
requests from plain lists, dicts or numpy arrays. The stubs must be generated first
(``python -m taco_client.generate``); names are loaded lazily so that the generator itself
imports without them.
"""

__version__ = "0.1.0"

_CLIENT = ("TacoClient",)
_MESSAGES = (
    "GAIN_NAMES",
    "MEASURE_NAMES",
    "AIRFRAME_NAMES",
    "LOOKAHEAD_POINTS",
    "COEFFICIENTS_PER_AXIS",
    "vec3",
    "quaternion",
    "gains",
    "gains_to_list",
    "gains_to_dict",
    "measures_to_list",
    "measures_to_dict",
    "cost_weights",
    "search_budget",
    "state",
    "lookahead",
    "polynomial_piece",
    "piecewise_polynomial",
    "trajectory_reference",
    "airframe_params",
    "vehicle_query",
    "prediction_row",
    "tune_request",
)
__all__ = ["pb", "pb_grpc", *_CLIENT, *_MESSAGES]


def __getattr__(name):
    if name in ("pb", "pb_grpc"):
        from . import _stubs as _pb

        return getattr(_pb, name)
    if name in _CLIENT:
        from . import client

        return getattr(client, name)
    if name in _MESSAGES:
        from . import messages

        return getattr(messages, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
