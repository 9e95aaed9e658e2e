"""Device adapters: every connection (serial, TCP, USB, NDI Wave, replay, LSL, sim) yields FrameBlocks; audio capture yields AudioBlocks."""
