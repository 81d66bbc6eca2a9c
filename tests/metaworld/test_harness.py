"""Unit tests of the harness's pure parts and one real Meta-World round trip.

``cd tests/metaworld && python -m unittest -v test_harness`` (needs requirements.txt and a
headless GL for the rendering test).
"""

import os
import tempfile
import unittest

import numpy as np

from zima_metaworld import env as mwenv
from zima_metaworld import tasks


class Adapter(unittest.TestCase):
    def test_delta_round_trip(self):
        obs = np.zeros(39)
        obs[0:4] = [0.05, 0.62, 0.15, 0.8]
        for a in ([0.5, -1.0, 0.25, 1.0], [0.0, 0.0, 0.0, -1.0], [1.0, 1.0, -1.0, 0.3]):
            target = mwenv.target_from_env_action(obs, a)
            back = mwenv.env_action_from_target(obs, target)
            np.testing.assert_allclose(back, a, atol=1e-9)

    def test_out_of_range_is_clipped(self):
        obs = np.zeros(39)
        target = mwenv.target_from_env_action(obs, [5.0, -5.0, 0.0, 3.0])
        np.testing.assert_allclose(target, [0.01, -0.01, 0.0, 1.0])
        far = mwenv.env_action_from_target(obs, [1.0, -1.0, 0.0, 2.0])
        np.testing.assert_allclose(far, [1.0, -1.0, 0.0, 1.0])


class Chunking(unittest.TestCase):
    """Chunk execution of the server policy, with the requests replaced by fixed chunks."""

    def policy(self, ensemble, replan, plans):
        from zima_metaworld.evaluate import ServerPolicy

        p = object.__new__(ServerPolicy)
        p.horizon, p.span, p.dt_steps = 3, 4.0, 2.0
        p.replan, p.ensemble = replan, ensemble
        it = iter(plans)
        p._request = lambda te, obs: next(it)
        p.reset(None, None)
        return p

    def targets(self, p, steps):
        obs = np.zeros(39)
        # env_action_from_target against a zero hand: delta = target / ACTION_SCALE (clipped)
        return [p.act(None, obs, k)[0] * mwenv.ACTION_SCALE for k in range(steps)]

    def plans(self):
        # x of the target: chunk A ramps 0 → 0.004, chunk B holds 0.002 (within the clip range)
        a = np.array([[0.0, 0, 0, 0], [0.002, 0, 0, 0], [0.004, 0, 0, 0]])
        b = np.array([[0.002, 0, 0, 0]] * 3)
        return [a, b, b, b]

    def test_newest_chunk_alone_by_default(self):
        xs = self.targets(self.policy(None, 2, self.plans()), 4)
        np.testing.assert_allclose(xs, [0.0, 0.001, 0.002, 0.002], atol=1e-12)

    def test_ensemble_averages_the_chunks_that_cover_the_step(self):
        # step 2: A at u = 1 (0.002) and B at u = 0 (0.002); step 3: A at 0.003, B at 0.002
        xs = self.targets(self.policy(0.0, 2, self.plans()), 4)
        np.testing.assert_allclose(xs, [0.0, 0.001, 0.002, 0.0025], atol=1e-12)
        # weights exp(-M·i), i = 0 for the oldest chunk: M = ln 3 weighs A three times B
        xs = self.targets(self.policy(np.log(3.0), 2, self.plans()), 4)
        np.testing.assert_allclose(xs[3], (3 * 0.003 + 0.002) / 4, atol=1e-12)

    def test_a_chunk_stops_voting_past_its_span(self):
        p = self.policy(0.0, 2, self.plans())
        self.targets(p, 6)
        # requests at steps 0, 2 and 4; at step 5, A (step 0) is 5 > 4 steps old: the two B remain
        self.assertEqual([t0 for _, t0 in p._plans], [2, 4])


class Resize(unittest.TestCase):
    def test_identity_and_constant(self):
        img = np.random.default_rng(0).integers(0, 256, size=(16, 16, 3), dtype=np.uint8)
        np.testing.assert_array_equal(mwenv.resize_bilinear(img, 16, 16), img)
        flat = np.full((64, 64, 3), 77, np.uint8)
        np.testing.assert_array_equal(mwenv.resize_bilinear(flat, 16, 16), np.full((16, 16, 3), 77, np.uint8))

    def test_matches_zima_canvas_sampling(self):
        # Canvas::pack samples a 4x downscale at source pixel centre 4x + 1.5: the mean of pixels
        # 4x+1 and 4x+2 in each direction.
        img = np.arange(64 * 64 * 3, dtype=np.int64).reshape(64, 64, 3) % 251
        img = img.astype(np.uint8)
        out = mwenv.resize_bilinear(img, 16, 16)
        x = img.astype(np.float64)
        expect = (x[1::4, 1::4] + x[1::4, 2::4] + x[2::4, 1::4] + x[2::4, 2::4]) / 4.0
        self.assertLessEqual(np.abs(out.astype(np.float64) - expect).max(), 0.5 + 1e-6)


class Tasks(unittest.TestCase):
    def test_splits(self):
        self.assertEqual(len(tasks.ML10_TRAIN), 10)
        self.assertEqual(len(tasks.ML10_TEST), 5)
        self.assertFalse(set(tasks.ML10_TRAIN) & set(tasks.ML10_TEST))
        self.assertTrue(set(tasks.TRAIN5) <= set(tasks.ML10_TRAIN))
        self.assertEqual(tasks.resolve("smoke,reach-v3"), ["reach-v3"])
        with self.assertRaises(SystemExit):
            tasks.resolve("no-such-task-v3")
        self.assertEqual(tasks.instruction("bin-picking-v3"), "bin picking")

    def test_benchmark_lists_match_metaworld(self):
        import metaworld

        ml10 = metaworld.ML10(seed=0)
        self.assertEqual(sorted(ml10.train_classes), sorted(tasks.ML10_TRAIN))
        self.assertEqual(sorted(ml10.test_classes), sorted(tasks.ML10_TEST))


class Intervals(unittest.TestCase):
    def test_wilson_matches_reference_values(self):
        from zima_metaworld.evaluate import wilson95

        # statsmodels 0.15 proportion_confint(k, n, method="wilson")
        for (k, n), (lo, hi) in {(0, 10): (0.0, 0.27753), (10, 10): (0.72247, 1.0), (5, 10): (0.23659, 0.76341),
                                 (66, 110): (0.50657, 0.68668)}.items():
            got = wilson95(k, n)
            self.assertAlmostEqual(got[0], lo, places=4)
            self.assertAlmostEqual(got[1], hi, places=4)
        self.assertEqual(wilson95(0, 0), [0.0, 1.0])

    def test_split_summary_pools_a_split(self):
        from zima_metaworld.evaluate import split_summary, wilson95

        results = {
            "a": {"split": "train", "successes": 3, "attempts": 4, "success_rate": 0.75, "mean_goal_distance_m": 0.1},
            "b": {"split": "train", "successes": 0, "attempts": 4, "success_rate": 0.0, "mean_goal_distance_m": None},
            "c": {"split": "heldout", "successes": 1, "attempts": 4, "success_rate": 0.25, "mean_goal_distance_m": 0.3},
        }
        s = split_summary(results, "train")
        self.assertEqual((s["episodes"], s["successes"]), (8, 3))
        self.assertAlmostEqual(s["task_macro_success"], 0.375)
        self.assertEqual(s["ci95"], wilson95(3, 8))
        self.assertAlmostEqual(s["mean_goal_distance_m"], 0.1)
        self.assertEqual(s["tasks"], {"a": [3, 4], "b": [0, 4]})


class RealEnv(unittest.TestCase):
    def test_render_and_record(self):
        from mcap_ros2.reader import read_ros2_messages

        from zima_metaworld import gen

        class Args:
            size, frame_every, post_success, max_steps, benchmark_seed, episodes, force = 32, 4, 4, 120, 0, 1, False

        with tempfile.TemporaryDirectory() as d:
            Args.out = d
            summary = gen.generate(["reach-v3"], Args, log=lambda m: None)
            info = summary["tasks"]["reach-v3"]
            self.assertEqual(info["episodes"], 1)
            path = os.path.join(d, "reach-v3.mcap")
            topics = {}
            for m in read_ros2_messages(path):
                topics.setdefault(m.channel.topic, []).append(m.ros_msg)
            self.assertEqual(len(topics["/joint_states"]), len(topics["/action"]) + 1)
            self.assertEqual(topics["/instruction"][0].data, "reach the goal position")
            png = bytes(topics["/wrist/image_raw/compressed"][0].data)
            self.assertTrue(png.startswith(b"\x89PNG"))
            # the recorded absolute targets give back the recorded env actions
            for js, act, raw in zip(topics["/joint_states"], topics["/action"], topics["/metaworld/env_action"]):
                obs = np.zeros(39)
                obs[0:4] = js.position
                np.testing.assert_allclose(mwenv.env_action_from_target(obs, act.data), np.clip(raw.data, -1, 1), atol=1e-9)
            # a second call with the same settings is served from the cache
            again = gen.generate(["reach-v3"], Args, log=lambda m: None)
            self.assertTrue(again["tasks"]["reach-v3"]["cached"])
            # video only: frames and the instruction, no state and no action of any kind
            Args.video_only = True
            gen.generate(["reach-v3"], Args, log=lambda m: None)
            vtopics = {m.channel.topic for m in read_ros2_messages(os.path.join(d, "video__reach-v3.mcap"))}
            self.assertIn("/wrist/image_raw/compressed", vtopics)
            self.assertIn("/instruction", vtopics)
            self.assertFalse({"/joint_states", "/action", "/metaworld/env_action"} & vtopics, vtopics)


if __name__ == "__main__":
    unittest.main()
