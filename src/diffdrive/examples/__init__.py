"""Examples of users' components (diffdrive.components), each in its two forms: a compiled law
that runs on the compiled loop, and a plain-Python one on (N, …) arrays that runs on the
step-by-step loop. Both forms call one formula, written with numpy ufuncs, compiled by numba
for scalars (the compiled form) and for arrays (the Python form): numpy's own ufuncs may differ
from numba's libm in the last bit, which a closed loop with a boundary layer amplifies to 1e-9.
A plain numpy law (docs/api.md, Components) works the same way."""
