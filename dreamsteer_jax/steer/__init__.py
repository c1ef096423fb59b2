"""DreamSteer: propose -> imagine -> score -> select, compiled as one function."""
