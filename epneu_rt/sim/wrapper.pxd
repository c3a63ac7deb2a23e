# Types for the compiled build of wrapper.py (setup.py; the code is the .py's). A C base, so
# that DelayedWorld (compiled) can derive from it; FaultyWorld (pure Python) still does.
cdef class WorldWrapper:
    cdef public object world
