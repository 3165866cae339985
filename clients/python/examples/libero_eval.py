#!/usr/bin/env python3
"""LIBERO evaluation against an IMLE-VLA server (needs the LIBERO simulator; see the README).

python clients/python/examples/libero_eval.py --head cimle --task-suite-name all
"""

from imle_vla_client.evaluation.libero import main

if __name__ == "__main__":
    main()
