"""Benchmarks: the cloth solver's speed against error, the Newton side-by-side, the splatter, and
the neural-versus-classical comparison runner."""
