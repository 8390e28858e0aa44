"""What one frame (or two) says about the state, as pure functions of numpy arrays (no graph, no GTSAM):
the zenith fix (``zenith_fix``), the body rate from the plates (``plate_rate``), changes of speed
(``speed_change``), the rotation between frames (``star_flow``) and the rate within one (``star_trail``)."""
