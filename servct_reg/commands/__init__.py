"""Sub-commands of ``servct-reg``; one module each, discovered by :mod:`servct_reg.cli`."""
