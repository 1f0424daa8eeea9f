"""Studies on the loop: modes, frequency responses, shaper selection, tuning, learning, fitting."""
