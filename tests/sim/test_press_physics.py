from benchmarks import press_physics


def test_the_press_probe_measures_each_part_face_and_force():
    result = press_physics.run()
    rows = {(r["face"], r["part"], r["force_n"]): r for r in result["rows"]}
    assert len(rows) == 2 * 3 * 2 and result["markdown"].count("\n") == len(rows) + 1
    for face in press_physics.FACES_MM:
        for force in press_physics.FORCES_N:
            hard, soft = rows[(face, "hard", force)], rows[(face, "soft", force)]
            # The gel carries the force: the same mean imprint for any part at the same force,
            # where a soft part needs a longer approach (and more frames) to reach it.
            assert abs(soft["imprint_mean_mm"] - hard["imprint_mean_mm"]) < 1e-3
            assert soft["approach_mm"] > 1.3 * hard["approach_mm"]
            assert soft["press_frames"] > hard["press_frames"]
            assert hard["frame_vs_hard_same_force"] == 0.0 < soft["frame_vs_hard_same_force"]
    curved = "curved R=40 mm"
    assert rows[(curved, "soft", 2.0)]["contact_share"] > rows[(curved, "hard", 2.0)]["contact_share"]
    assert rows[(curved, "hard", 6.0)]["contact_share"] > rows[(curved, "hard", 2.0)]["contact_share"]
