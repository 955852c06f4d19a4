"""`python -m fluxtrack`: the same as the `fluxtrack` command."""

from fluxtrack.cli import main

raise SystemExit(main())
