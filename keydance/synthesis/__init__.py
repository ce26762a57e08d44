"""From keyframes and controls to a finished dance: keyframes, controls, the network, the
velocity-factor following step, foot lock and export."""
