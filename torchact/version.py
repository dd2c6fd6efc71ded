"""The package version, in a module of its own so that modules below the package's front door
(``config``'s sidecar, ``amortised``'s checkpoints) can read it without importing ``torchact`` itself."""

__version__ = "0.1.0"
