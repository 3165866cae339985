#!/usr/bin/env python3
"""LIBERO evaluation against an IMLE-VLA server (needs the LIBERO simulator; see the README).

python clients/python/examples/libero_eval.py --task_suite_name libero_10 --n-action-steps 10
"""

from imle_vla_client.evaluation.libero import cli

if __name__ == "__main__":
    cli()
