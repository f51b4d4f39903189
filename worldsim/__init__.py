"""The physical world of the cleaning task: arena, dirt, bodies, sensors. Pure, seeded, no I/O.

The world never reads a genome: it sees each robot only as a body that turns and carries a tool.
`worldsim.world` compiles its loops with numba; import it only where the world runs, so that
robot processes (which need `worldsim.scenario` alone) stay small.
"""
