"""The MABX UDP protocol codec, the bridge node and the virtual MABX."""
