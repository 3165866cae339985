#!/usr/bin/env python3
"""DROID evaluation against an IMLE-VLA server (see imle_vla_client.evaluation.droid for the flags).

    python clients/python/examples/droid_eval.py --robot franky-sim --head cimle \
        --instruction "pick up the cube" --episodes 2 --success 0 --max-timesteps 60
"""

from imle_vla_client.evaluation.droid import main

if __name__ == "__main__":
    main()
