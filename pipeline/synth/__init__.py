"""The generated test scenes (`synth`): the room, its ray casting and the sequence writer."""
