"""Physical constants shared by the body motions and the cloth energy (SI units, y up)."""

#: standard gravity, m/s^2, pulling along -y
GRAVITY: float = 9.81
