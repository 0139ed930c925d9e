"""The change report of a replayed or recorded drive (no rclpy): ``changes``
(/changes messages -> per-object records with temporal k-of-n voting, JSON Lines
read / write, evaluation against a synth bag's ground truth) and ``sheets``
(PNG contact sheets and the text summary)."""
