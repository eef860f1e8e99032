"""The cloth physics layer: the static model, the changing state and the material, garments and
their placement, the one energy (torch reference), body contacts, the stepper seam and the
steppers over it (skinned, classical implicit/explicit Euler, two-grid)."""
