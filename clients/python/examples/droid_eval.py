#!/usr/bin/env python3
"""DROID evaluation: openpi's examples/droid/main.py, drop-in (imle_vla_client.evaluation.droid).

    python clients/python/examples/droid_eval.py --remote_host=<server> --remote_port=8000 \
        --external_camera=left --open_loop_horizon 8        # on a DROID station
    python clients/python/examples/droid_eval.py --robot kinematic --synthetic-cameras \
        --remote_host 127.0.0.1 --instruction "pick up the cube" --episodes 2 --success 0
"""

from imle_vla_client.evaluation.droid import cli

if __name__ == "__main__":
    cli()
