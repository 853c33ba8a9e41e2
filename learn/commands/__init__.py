"""``fwuav`` subcommands of the learning layer (training, evaluation, pipeline, report); registered as entry points."""
