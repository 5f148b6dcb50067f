"""10^6 fuzzed frames onto the bus of a running ``ecoshift controller``, then through the log
decoder (plant_sim.process_fuzz; criteria and result in docs/reliability.md).

    python bench/process_fuzz.py --frames 1000000 --out runs/process_fuzz
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plant_sim.process_fuzz import main

if __name__ == "__main__":
    sys.exit(main())
