"""The double-layer avatar: the subject folder format, synthetic subjects and their independent
rasterizer, the avatar model with its deformation and colour networks, the losses of Eq. 10-15,
and the fit."""
