"""The C backend: CasADi-generated C99 kernels in one self-contained file, run through ctypes."""
