"""Hardware drivers: the serial digitizer and the Modbus lamp bank (no estimation, no app, no sim)."""
