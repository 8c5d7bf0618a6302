"""The paper's stages and the jobs built from them: preparation, diffusion, inversion, fill, bake, outputs."""
