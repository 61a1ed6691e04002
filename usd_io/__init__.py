"""OpenUSD exchange for warpcage: the only part of the project that imports ``pxr``."""
