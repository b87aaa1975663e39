"""Network modules: sparse 3D encoder, vision encoder, Q-former, readout, state encoder, heads."""
