"""Exceptions that carry the server's status code and message."""

from __future__ import annotations

from enum import IntEnum


class StatusCode(IntEnum):
    """gRPC status codes (the numbering the proto's `Status.code` uses)."""

    OK = 0
    CANCELLED = 1
    UNKNOWN = 2
    INVALID_ARGUMENT = 3
    DEADLINE_EXCEEDED = 4
    NOT_FOUND = 5
    ALREADY_EXISTS = 6
    PERMISSION_DENIED = 7
    RESOURCE_EXHAUSTED = 8
    FAILED_PRECONDITION = 9
    ABORTED = 10
    OUT_OF_RANGE = 11
    UNIMPLEMENTED = 12
    INTERNAL = 13
    UNAVAILABLE = 14
    DATA_LOSS = 15
    UNAUTHENTICATED = 16

    @classmethod
    def from_int(cls, value: int) -> StatusCode:
        try:
            return cls(value)
        except ValueError:
            return cls.UNKNOWN


class PolicyError(Exception):
    """A request the server (or the transport) refused. `code` and `message` are the server's."""

    def __init__(self, code: StatusCode, message: str, request_id: str = "") -> None:
        self.code = code
        self.message = message
        self.request_id = request_id
        where = f" (request {request_id})" if request_id else ""
        super().__init__(f"{code.name}: {message}{where}")


class InvalidObservation(PolicyError):
    """The observation was rejected before sending (client-side check) or by the server."""

    def __init__(self, message: str, request_id: str = "") -> None:
        super().__init__(StatusCode.INVALID_ARGUMENT, message, request_id)


def error_from_status(code: int, message: str, request_id: str = "") -> PolicyError:
    status = StatusCode.from_int(code)
    if status is StatusCode.INVALID_ARGUMENT:
        return InvalidObservation(message, request_id)
    return PolicyError(status, message, request_id)
