"""The benchmark: step, compile, real-loop and grid timings, with the instruments that measure them."""
