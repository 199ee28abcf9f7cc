//! stu-hil: learns and corrects star tracker focal-plane distortion with a GRNN.
