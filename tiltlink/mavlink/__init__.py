"""The MAVLink side: the link, the wire format and signing, parameters and commands, the output."""

__all__: list[str] = []
