"""Everything that runs the lab: control, rigs, the loop, the API, the 3D view, the CLI."""
