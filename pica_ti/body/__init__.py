"""The body: the Anny rig with pica_ti's own forward kinematics and linear blend skinning, the
motion format, and the procedural motions."""
