from common.naming import natural_key


def test_natural_key_orders_numbered_frames():
    names = ["10.jpg", "2.jpg", "1.jpg", "frame_0011.png", "frame_0002.png", "a.jpg"]
    assert sorted(names, key=natural_key) == ["1.jpg", "2.jpg", "10.jpg", "a.jpg", "frame_0002.png", "frame_0011.png"]


def test_natural_key_empty():
    assert sorted([], key=natural_key) == []
