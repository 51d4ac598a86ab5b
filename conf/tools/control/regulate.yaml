# Bring each test initial state to rest at the bottom of the potential well it starts in
# (pendulum: hanging at rest; Duffing: its well; Van der Pol: the origin, out of reach within the
# bound, so this minimises the oscillation's size). Scored by the mean distance to that state.
task: regulate
