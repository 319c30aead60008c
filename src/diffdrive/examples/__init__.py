"""Examples of users' components (diffdrive.components), each in its two forms: a compiled law
that runs on the compiled loop, and a plain-Python one on (N, …) arrays that runs on the
step-by-step loop. Both forms call one formula, written with numpy ufuncs, which numba
compiles for scalars and numpy evaluates on arrays."""
