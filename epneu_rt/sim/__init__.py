"""The simulated bench: ``plant`` (eq. (1) integrated), ``sensors``, ``faults`` (fault
injection), ``world`` (all three behind the protocol the sim HAL backend takes), and the
CAN bench ``emulator``. Imports from the control layer only the bench model."""
