"""The faces: drivers of the closed loop for live and real-time runs, Gymnasium, OPC UA and FMI."""
