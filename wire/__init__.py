"""The shared wire contract: protobuf messages, Zenoh key expressions, encoding and QoS helpers."""

from mavswarm.wire.gen.mavswarm.v1 import messages_pb2 as pb

__all__ = ["pb"]
