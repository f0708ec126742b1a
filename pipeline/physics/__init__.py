"""What the liquid is: sucrose index n(w), the diffusion profile w(z, t), the index field n(x), Fresnel."""
