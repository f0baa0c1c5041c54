"""The process runtime: one RT process (proc), starting and stopping a loop (runctl), numba cache
hygiene (kernelcache), threads named in the OS (osthread)."""
