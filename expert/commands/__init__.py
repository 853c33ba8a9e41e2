"""``fwuav`` subcommands of the expert layer (orbit finder, MPC expert); registered as entry points."""
