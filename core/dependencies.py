"""The packages the engine's worker imports: import name → the distribution that provides it,
as requirements.txt names it. The add-on checks a Python for training against these, and a
command line that lacks one says which to install."""

MODULES = {
    "torch": "torch",
    "scipy": "scipy",
    "skimage": "scikit-image",
    "trimesh": "trimesh",
    "igl": "libigl",
    "numba": "numba",
    "numpy": "numpy",
}
