"""MAVLink vehicle link: the only code that knows NED."""
