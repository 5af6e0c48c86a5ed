"""``python -m flower_data.synth --out DIR``: write the twins."""

from flower_data.synth.twins import main

raise SystemExit(main())
