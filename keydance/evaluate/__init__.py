"""The paper's evaluation protocol (SPEC 7): methods scored on transitions of held-out clips."""
