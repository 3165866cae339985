"""What the DROID and LIBERO scripts share: both flag spellings, the transport, the policy."""

from __future__ import annotations

import argparse
from typing import Any

DEFAULT_PORTS = {"websocket": 8000, "grpc": 50051}


def flag_adder(p: argparse.ArgumentParser | Any) -> Any:
    """`add("--open-loop-horizon", ...)` also accepts `--open_loop_horizon`, as tyro does."""

    def add(flag: str, *more: str, **kwargs: Any) -> Any:
        names = [flag, *more]
        for name in (flag, *more):
            if "-" in name[2:]:
                names.append("--" + name[2:].replace("-", "_"))
        return p.add_argument(*names, **kwargs)

    return add


def make_policy(
    transport: str,
    host: str,
    port: int,
    *,
    robot: str,
    head: str | None = None,
    flow_steps: int | None = None,
    api_key: str | None = None,
    image_format: str = "raw",
    jpeg_quality: int = 90,
) -> Any:
    """An openpi-style policy (`infer(obs) -> dict`, `close()`) over websocket or gRPC."""
    if transport == "grpc":
        from imle_vla_client.openpi_policy import ImleVlaPolicy

        return ImleVlaPolicy(
            host,
            port,
            head=head,
            flow_steps=flow_steps,
            api_key=api_key,
            robot=robot,
            timeout_s=120.0,
            image_format=image_format,
            jpeg_quality=jpeg_quality,
        )
    if transport != "websocket":
        raise ValueError(f"transport must be websocket or grpc, not {transport!r}")
    if image_format != "raw":
        raise ValueError("the openpi websocket protocol carries images as arrays: use grpc")
    from imle_vla_client.websocket_policy import WebsocketClientPolicy

    extra: dict[str, Any] = {}
    if head is not None:
        extra["head"] = head
    if flow_steps is not None:
        extra["flow_steps"] = flow_steps
    return WebsocketClientPolicy(host, port, api_key, extra=extra)
