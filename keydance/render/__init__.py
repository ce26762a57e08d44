"""Pictures of motion: animations, plots, the HTML viewer, training curves."""
