"""The generated taco.v1 modules: ``pb`` (messages, ``taco_pb2``) and ``pb_grpc`` (stubs).

Fails with a clear ImportError when ``python -m taco_client.generate`` has not been run.
"""

try:
    from ._generated import taco_pb2 as pb
    from ._generated import taco_pb2_grpc as pb_grpc
except ModuleNotFoundError as e:  # only a missing stub; other errors (versions) propagate
    if not (e.name or "").startswith(__package__ + "._generated"):
        raise
    raise ImportError(
        "taco_client: the taco.v1 gRPC stubs are not generated. Run "
        "`python -m taco_client.generate` (needs the repository's proto/taco-proto/proto/taco/v1/taco.proto, "
        "or --proto-root DIR)."
    ) from e

__all__ = ["pb", "pb_grpc"]
