"""The station description library: the swab holder, patient bite block and tube rack, and their geometry."""
